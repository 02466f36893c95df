"""Arms from robot descriptions (sfftac_jax/robots): the library's dynamics against closed forms and the
structure every rigid arm has (M SPD, Mdot - 2C skew, energy conserved, G = dP/dq), and bad input."""

import math

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfftac_jax.disturbance import JointDisturbance, PaperDisturbance
from sfftac_jax.initial_states import Q_RANGE, QD_RANGE, sample_initial_states
from sfftac_jax.optimal_control import casadi_model
from sfftac_jax.plant import TwoLinkArm, paper_true_arm
from sfftac_jax.reference import ExponentialReference, PaperReference
from sfftac_jax.robots import NAMES, RobotDescriptionError, URDFArm, get_robot
from sfftac_jax.robots import puma560 as puma_spec
from sfftac_jax.robots.urdf_arm import load_urdf
from sfftac_jax.uncertainty import PlantSpread, batch_of, plant_row, sample_plants

pytest.importorskip("adam")


def two_link_urdf(arm: TwoLinkArm) -> str:
    """The paper's arm as a URDF: point masses m1, m2 at the link tips, joints about z, gravity along -y
    (q measured from the horizontal); J1, J2 enter M only on its diagonal, so they are armature."""
    return f"""<?xml version="1.0"?>
<robot name="two_link">
  <link name="base"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14" upper="3.14" effort="30" velocity="10"/></joint>
  <link name="link1"><inertial><origin xyz="{arm.l1!r} 0 0" rpy="0 0 0"/><mass value="{arm.m1!r}"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
  <joint name="j2" type="revolute"><parent link="link1"/><child link="link2"/>
    <origin xyz="{arm.l1!r} 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3.14" upper="3.14" effort="30" velocity="10"/></joint>
  <link name="link2"><inertial><origin xyz="{arm.l2!r} 0 0" rpy="0 0 0"/><mass value="{arm.m2!r}"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
</robot>
"""


@pytest.fixture(scope="module")
def two_link_model(tmp_path_factory):
    arm = paper_true_arm()
    path = tmp_path_factory.mktemp("urdf") / "two_link.urdf"
    path.write_text(two_link_urdf(arm))
    return load_urdf(str(path), (0.0, -arm.g, 0.0))


def urdf_two_link(model, link_scale=(1.0, 1.0), payload=0.0):
    arm = paper_true_arm()
    return URDFArm(model=model, link_scale=jnp.asarray(link_scale), payload=jnp.asarray(payload),
                   armature=jnp.array([arm.J1, arm.J2]))


def random_states(n, key=0, q_scale=3.0, qd_scale=2.0, dof=2):
    kq, kqd = jax.random.split(jax.random.PRNGKey(key))
    return (np.asarray(jax.random.uniform(kq, (n, dof), minval=-q_scale, maxval=q_scale)),
            np.asarray(jax.random.uniform(kqd, (n, dof), minval=-qd_scale, maxval=qd_scale)))


@pytest.mark.parametrize("scale, payload", [((1.0, 1.0), 0.0), ((0.8, 1.3), 0.0), ((1.1, 0.7), 0.35)])
def test_library_two_link_equals_closed_form(two_link_model, scale, payload):
    # link k's inertia times s_k is m_k times s_k for a point mass; a payload at link 2's frame origin
    # (joint 2, where m1 sits) adds to m1. Exercises the per-link inertia hook against the closed form.
    arm = urdf_two_link(two_link_model, scale, payload)
    base = paper_true_arm()
    closed = TwoLinkArm(m1=base.m1 * scale[0] + payload, m2=base.m2 * scale[1])
    qs, qds = random_states(16)
    M = jax.jit(jax.vmap(arm.mass_matrix))(qs)
    b = jax.jit(jax.vmap(arm.bias))(qs, qds)
    np.testing.assert_allclose(M, jax.vmap(closed.mass_matrix)(qs), rtol=0, atol=1e-12)
    np.testing.assert_allclose(b, jax.vmap(closed.bias)(qs, qds), rtol=0, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(arm.coriolis)(qs, qds), jax.vmap(closed.coriolis)(qs, qds), atol=1e-12)
    np.testing.assert_allclose(jax.vmap(arm.potential_energy)(qs), jax.vmap(closed.potential_energy)(qs), atol=1e-12)


@pytest.fixture(scope="module")
def puma():
    return get_robot("puma560")


def test_puma_description_matches_published_parameters(puma):
    model = puma.true_arm.model
    assert model.n == 6 and puma.n == 6
    masses = model.link_inertias[:, 0, 0]
    np.testing.assert_allclose(masses, [link["m"] for link in puma_spec.DH], rtol=1e-15)
    np.testing.assert_allclose(model.lower, [link["qlim"][0] for link in puma_spec.DH], rtol=1e-15)
    np.testing.assert_allclose(puma.true_arm.armature, [l_["Jm"] * l_["G"] ** 2 for l_ in puma_spec.DH])
    # The URDF's frames are the standard DH frames: at q = 0 the wrist centre sits at the DH
    # chain's (a2 + ... ) position computed here from the table alone.
    T = np.eye(4)
    for link in puma_spec.DH:
        c, s = math.cos(link["alpha"]), math.sin(link["alpha"])
        T = T @ np.array([[1, 0, 0, link["a"]], [0, c, -s, 0], [0, s, c, link["d"]], [0, 0, 0, 1]])
    np.testing.assert_allclose(np.asarray(model.link_frames(jnp.zeros(6)))[-1, :3, 3], T[:3, 3], atol=1e-12)


def test_puma_torque_limits_hold_the_arm_against_gravity(puma):
    """The documented torque limits (docs/robots.md) exceed the largest gravity torque over the joint
    ranges on every joint: 46 N m (joint 2), 8.8 N m (joint 3), the wrist's below 0.03 N m."""
    low, high = puma.q_range
    qs = jax.random.uniform(jax.random.PRNGKey(11), (20_000, 6), minval=jnp.asarray(low), maxval=jnp.asarray(high))
    G = np.abs(np.asarray(jax.jit(jax.vmap(puma.true_arm.gravity))(qs))).max(axis=0)
    assert np.all(G < 0.5 * puma.u_max), (G, puma.u_max)
    assert 40 < G[1] < 50 and 7 < G[2] < 10 and np.all(G[3:] < 0.03), G


def test_puma_mass_matrix_symmetric_positive_definite(puma):
    qs, _ = random_states(32, key=1, dof=6)
    M = np.asarray(jax.jit(jax.vmap(lambda q: puma.true_arm.mass_matrix(q)))(qs))
    np.testing.assert_allclose(M, np.swapaxes(M, 1, 2), atol=1e-14)
    assert np.all(np.linalg.eigvalsh(M)[:, 0] > 0)


def test_puma_mdot_minus_2c_skew_and_c_from_library_bias(puma):
    arm = puma.true_arm
    qs, qds = random_states(8, key=2, dof=6)

    @jax.jit
    def parts(q, qd):
        _, Mdot = jax.jvp(arm.mass_matrix, (q,), (qd,))
        return Mdot, arm.coriolis(q, qd), arm.gravity(q), arm.bias(q, qd)

    for q, qd in zip(qs, qds, strict=True):
        Mdot, C, G, b = (np.asarray(a) for a in parts(jnp.asarray(q), jnp.asarray(qd)))
        N = Mdot - 2 * C  # C from the Christoffel symbols of the library's CRBA
        np.testing.assert_allclose(N + N.T, 0.0, atol=1e-12 * (1 + np.abs(Mdot).max()))
        # and C qd + G from them equals the library's recursive Newton-Euler (a separate algorithm)
        np.testing.assert_allclose(C @ qd + G, b, atol=1e-11)


def test_casadi_expressions_in_jax_equal_adams_jax_backend(puma):
    """The simulator's M and C qd + G (adam's algorithms through its CasADi backend, replayed in JAX) equal
    adam's JAX backend on the same URDF, for random plants, and so do their forward-mode derivatives."""
    model = puma.true_arm.model
    qs, qds = random_states(16, key=7, dof=6)
    scales = np.asarray(jax.random.uniform(jax.random.PRNGKey(8), (16, 6), minval=0.6, maxval=1.4))
    payloads = np.linspace(0.0, 2.0, 16)

    @jax.jit
    @jax.vmap
    def both(q, qd, s, p):
        fast = (model.mass_matrix(q, s, p), model.bias(q, qd, s, p))
        ref = (model.adam_mass_matrix(q, s, p), model.adam_bias(q, qd, s, p))
        # derivatives along qd (for q) and along the link scales, as the tuner's forward mode takes them
        d_fast = jax.jvp(lambda q, s: model.bias(q, qd, s, p) + model.mass_matrix(q, s, p) @ qd, (q, s), (qd, s))[1]
        d_ref = jax.jvp(lambda q, s: model.adam_bias(q, qd, s, p) + model.adam_mass_matrix(q, s, p) @ qd, (q, s),
                        (qd, s))[1]
        return fast, ref, d_fast, d_ref

    (M, b), (M_ref, b_ref), d, d_ref = both(qs, qds, scales, payloads)
    np.testing.assert_allclose(M, M_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b, b_ref, rtol=0, atol=1e-12 * (1 + np.abs(b_ref).max()))
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-11 * (1 + np.abs(d_ref).max()))


def test_puma_gravity_is_finite_difference_of_potential(puma):
    arm = puma.true_arm
    qs, _ = random_states(6, key=3, dof=6)
    P = jax.jit(lambda q: arm.potential_energy(q))
    h = 1e-6
    for q in qs:
        fd = np.array([(P(q + h * e) - P(q - h * e)) / (2 * h) for e in np.eye(6)])
        np.testing.assert_allclose(np.asarray(arm.gravity(q)), fd, rtol=1e-7, atol=1e-7)


def test_puma_energy_conserved_without_input(puma):
    arm = puma.true_arm

    def free(t, x, arm):
        return jnp.concatenate([x[6:], arm.forward_dynamics(x[:6], x[6:], jnp.zeros(6))])

    def energy(x):
        q, qd = x[:6], x[6:]
        return 0.5 * qd @ arm.mass_matrix(q) @ qd + arm.potential_energy(q)

    x0 = jnp.concatenate([jnp.array([0.3, 0.8, -1.5, 0.4, -0.6, 0.2]), jnp.array([1.0, -0.5, 0.8, 2.0, -1.5, 1.0])])
    sol = diffrax.diffeqsolve(diffrax.ODETerm(free), diffrax.Dopri8(), 0.0, 1.0, 1e-3, x0, args=arm,
                              saveat=diffrax.SaveAt(ts=jnp.linspace(0, 1, 11)),
                              stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-11), max_steps=100000)
    E = np.asarray(jax.vmap(energy)(sol.ys))
    assert np.ptp(np.asarray(sol.ys[:, :6])) > 0.5  # it moved
    np.testing.assert_allclose(E, E[0], rtol=0, atol=1e-8 * (1 + abs(E[0])))


def test_plant_spread_scales_every_link(puma):
    plants = sample_plants(jax.random.PRNGKey(0), 64, PlantSpread(0.2, (0.0, 0.5)), puma.true_arm)
    assert plants.link_scale.shape == (64, 6) and plants.payload.shape == (64,)
    assert np.all((plants.link_scale >= 0.8) & (plants.link_scale <= 1.2))
    assert np.all((plants.payload >= 0.0) & (plants.payload <= 0.5))
    assert len(np.unique(plants.link_scale[:, 0])) == 64
    nominal = sample_plants(jax.random.PRNGKey(0), 3, PlantSpread(), puma.true_arm)
    np.testing.assert_array_equal(nominal.link_scale, 1.0)
    # a plant of the batch is an arm whose M moves with its own scales
    p = plant_row(plants, 5)
    q = jnp.array([0.1, 0.7, -1.2, 0.3, 0.5, -0.4])
    assert not np.allclose(np.asarray(p.mass_matrix(q)), np.asarray(puma.true_arm.mass_matrix(q)))


def test_plant_spread_describes_what_it_scales(puma):
    """Summaries name the scaled parameters of the arm the spread perturbs: the two-link fields, or every link."""
    spread = PlantSpread(0.2, (0.0, 0.5))
    assert spread.describe()["scaled"] == ["m1", "m2", "J1", "J2"]
    assert spread.describe(paper_true_arm())["scaled"] == ["m1", "m2", "J1", "J2"]
    scaled = spread.describe(puma.true_arm)["scaled"]
    assert scaled == [f"{name} (spatial inertia)" for name in puma.true_arm.model.link_names] and len(scaled) == 6


@pytest.mark.parametrize("name", ["two-link", "puma560"])
def test_an_arm_scales_a_batch_as_each_of_its_plants(name):
    """What a spread does is the arm's own: `scaled` on a batch (factors (N, box_size)) is each plant scaled by its
    own row, with one name per factor, and the parameters written out are its parameter_fields."""
    robot = get_robot(name)
    arm = robot.true_arm
    assert arm.n_joints == robot.n and len(arm.scaled_names()) == arm.box_size
    rng = np.random.default_rng(0)
    factors, payload = rng.uniform(0.8, 1.2, (3, arm.box_size)), rng.uniform(0.0, 0.5, 3)
    batch = batch_of(arm, 3).scaled(factors, payload)
    for i in range(3):
        for a, b in zip(jax.tree.leaves(plant_row(batch, i)), jax.tree.leaves(arm.scaled(factors[i], payload[i])),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert list(batch.parameter_arrays("p_")) == [f"p_{f}" for f in arm.parameter_fields]
    assert list(arm.parameters()) == list(arm.parameter_fields)


def test_robot_facts_say_what_the_commands_need(puma):
    """The facts the commands read instead of asking which arm a robot has (robots/__init__.py)."""
    two = get_robot("two-link")
    # The two-link draws are those of every earlier run: scalar ranges, as before robots existed.
    assert two.sample_q_range == Q_RANGE
    key = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(two.sample_states(key, 5), sample_initial_states(key, 5, 2, Q_RANGE, QD_RANGE))
    assert two.optimality_gap and not two.vmapped_rollouts and two.u_max is None
    assert (two.cases_name, two.true_arm_name) == ("paper cases", "paper_true_arm")
    assert two.true_arm.baseline_twin() is None
    np.testing.assert_array_equal(puma.sample_q_range, puma.q_range)  # per joint
    assert not puma.optimality_gap and puma.vmapped_rollouts
    assert (puma.cases_name, puma.true_arm_name) == ("puma560 cases", "puma560")
    assert puma.state_distribution.endswith("[-1, 1]^6 (robot puma560)")
    q = jnp.array([0.1, 0.7, -1.2, 0.3, 0.5, -0.4])
    np.testing.assert_allclose(puma.true_arm.baseline_twin().mass_matrix(q), puma.true_arm.mass_matrix(q),
                               rtol=0, atol=1e-12)
    with pytest.raises(TypeError, match="needs its robot"):  # the paper's reference and disturbance are 2-joint
        casadi_model(puma.true_arm)


def test_nominal_model_is_0_8_of_every_link(puma):
    q, qd = jnp.array([0.1, 0.7, -1.2, 0.3, 0.5, -0.4]), jnp.array([0.3, -0.2, 0.5, 1.0, -1.0, 0.4])
    A = np.diag(np.asarray(puma.true_arm.armature))
    np.testing.assert_allclose(np.asarray(puma.nominal_arm.mass_matrix(q)) - A,
                               0.8 * (np.asarray(puma.true_arm.mass_matrix(q)) - A), atol=1e-13)
    np.testing.assert_allclose(puma.nominal_arm.bias(q, qd), 0.8 * puma.true_arm.bias(q, qd), atol=1e-12)


def test_paper_reference_and_disturbance_are_the_n_joint_profiles():
    ref = ExponentialReference(q_start=jnp.array([0.2, 2.0]), q_final=jnp.array([1.25, 1.25]))
    dist = JointDisturbance(hf=jnp.array([0.5, 0.5]), lf=jnp.array([2.0, 1.0]), omega=jnp.array([1.0, 2.0]),
                            phase=jnp.array([0.0, math.pi / 2]))
    for t in np.linspace(0.0, 10.0, 37):
        for a, b in zip(ref(t), PaperReference()(t), strict=True):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
        np.testing.assert_allclose(dist(t), PaperDisturbance()(t), rtol=0, atol=1e-14)
    # qd_d and qdd_d are the derivatives of q_d
    t = jnp.asarray(0.7)
    np.testing.assert_allclose(jax.jacfwd(lambda s: ref(s)[0])(t), ref(t)[1], atol=1e-14)
    np.testing.assert_allclose(jax.jacfwd(lambda s: ref(s)[1])(t), ref(t)[2], atol=1e-14)


def test_puma_reference_starts_at_rest_inside_the_limits(puma):
    q0, qd0, _ = puma.reference(0.0)
    qf = puma.reference(60.0)[0]
    np.testing.assert_allclose(q0, puma_spec.Q_START, atol=1e-15)
    np.testing.assert_allclose(qd0, 0.0, atol=1e-15)
    np.testing.assert_allclose(qf, puma_spec.Q_FINAL, atol=1e-12)
    lo, hi = puma.q_range
    assert np.all((lo <= np.asarray(q0)) & (np.asarray(q0) <= hi) & (lo <= np.asarray(qf)) & (np.asarray(qf) <= hi))


def test_two_link_robot_is_the_paper_loop():
    robot = get_robot("two-link")
    assert robot.n == 2 and robot.u_max is None and NAMES[0] == "two-link"
    loop = robot.closed_loop("sfftac")
    assert isinstance(loop.plant, TwoLinkArm) and isinstance(loop.reference, PaperReference)


@pytest.mark.parametrize("text, match", [
    ("not xml at all", "not a valid URDF"),
    ('<robot name="r"><link name="a"/></robot>', "no revolute joint"),
    ('<robot name="r"><link name="a"/><link name="b"/><link name="c"/>'
     '<joint name="j1" type="revolute"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/><limit effort="1" lower="-1" upper="1" velocity="1"/></joint>'
     '<joint name="j2" type="revolute"><parent link="a"/><child link="c"/><axis xyz="0 0 1"/><limit effort="1" lower="-1" upper="1" velocity="1"/></joint></robot>',
     "serial"),
    ('<robot name="r"><link name="a"/><link name="b"/>'
     '<joint name="j1" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/><limit effort="1" lower="-1" upper="1" velocity="1"/></joint></robot>',
     "only revolute"),
    ('<robot name="r"><link name="a"/><link name="b"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>'
     '<joint name="j1" type="continuous"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/></joint></robot>',
     "effort"),
])
def test_malformed_descriptions_are_refused(tmp_path, text, match):
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(RobotDescriptionError, match=match) as err:
        get_robot(str(path))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("name, match", [("kuka", "unknown robot"), ("missing.urdf", "no such file")])
def test_unknown_robot_is_refused(name, match):
    with pytest.raises(RobotDescriptionError, match=match):
        get_robot(name)


def one_joint_urdf(mass="1.0", ixx="0.1", iyy="0.1", izz="0.1", ixy="0", declaration=""):
    """A one-link arm (revolute about z) with the given inertial of its moving link `arm`."""
    return (f'{declaration}<robot name="r"><link name="base"/><link name="arm"><inertial><origin xyz="0.5 0 0"/>'
            f'<mass value="{mass}"/><inertia ixx="{ixx}" ixy="{ixy}" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/>'
            '</inertial></link><joint name="j1" type="revolute"><parent link="base"/><child link="arm"/>'
            '<axis xyz="0 0 1"/><limit effort="10" lower="-3" upper="3" velocity="1"/></joint></robot>')


def test_a_urdf_with_an_encoding_declaration_loads(tmp_path):
    # Most published URDFs begin so; lxml refused the text as a str ("Unicode strings with encoding declaration").
    path = tmp_path / "declared.urdf"
    path.write_bytes(one_joint_urdf(declaration='<?xml version="1.0" encoding="UTF-8"?>\n').encode())
    robot = get_robot(str(path))
    assert robot.n == 1
    M = np.asarray(robot.true_arm.mass_matrix(jnp.zeros(1)))
    np.testing.assert_allclose(M, [[0.1 + 1.0 * 0.5**2]], rtol=1e-12)  # izz + m r^2


@pytest.mark.parametrize("inertial, match", [
    (dict(mass="-1"), "mass -1 kg"),
    (dict(mass="0"), "mass 0 kg"),
    (dict(ixx="-0.1"), "not positive semi-definite"),
    (dict(ixy="0.5"), "not positive semi-definite"),  # ixx = iyy = 0.1 with ixy = 0.5: eigenvalues -0.4, 0.6
    (dict(ixx="0.01", iyy="0.01", izz="0.1"), "triangle inequality"),
])
def test_a_non_physical_link_is_refused_by_name(tmp_path, inertial, match):
    path = tmp_path / "bad_link.urdf"
    path.write_text(one_joint_urdf(**inertial))
    with pytest.raises(RobotDescriptionError, match=match) as err:
        get_robot(str(path))
    assert "link 'arm'" in str(err.value) and "\n" not in str(err.value)


def test_point_masses_and_the_shipped_puma_are_accepted(tmp_path):
    # Zero moments (the point masses of the paper's arm) are physical; the published PUMA's link 1 (mass 0, one
    # moment about its joint axis) is exempt by design (robots/__init__.py).
    path = tmp_path / "point.urdf"
    path.write_text(one_joint_urdf(ixx="0", iyy="0", izz="0"))
    assert get_robot(str(path)).n == 1
    assert get_robot("puma560").n == 6
