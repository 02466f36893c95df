"""The Panda and the UR5e, and MuJoCo as the true plant (sfftac_jax/mujoco_plant.py, docs/mujoco.md).

The checks are independent of the code they check: the project's rigid-body model of each arm (adam on the
shipped URDF) against MuJoCo's C library and against Pinocchio on the shipped MJCF; the MJX plant against
MuJoCo's C library stepping the same model with the same torques; a simulate run replayed in MuJoCo from the
files it wrote."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_cli import assert_refused, run_cli

from sfftac_jax.robots import DATA, get_robot
from sfftac_jax.robots.description import generated_by, mjcf, urdf

mujoco = pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")
pytest.importorskip("adam")

from sfftac_jax.mujoco_plant import MuJoCoSettings, mujoco_arm, replay  # noqa: E402

ARMS = ("panda", "ur5e")


def random_states(robot, k: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    lo, hi = robot.q_range
    return rng.uniform(lo, hi, (k, robot.n)), rng.uniform(-2.0, 2.0, (k, robot.n))


@pytest.mark.parametrize("name", ARMS)
def test_shipped_files_are_written_from_the_table(name):
    """The shipped URDF and MJCF are what `python -m sfftac_jax.robots.NAME` writes from the arm's table."""
    import importlib

    module = importlib.import_module(f"sfftac_jax.robots.{name}")
    header = generated_by(f"sfftac_jax.robots.{name}")
    assert (DATA / f"{name}.urdf").read_text() == urdf(name, module.LINKS, header)
    assert (DATA / f"{name}.xml").read_text() == mjcf(name, module.LINKS, header)


@pytest.mark.parametrize("name", ARMS)
def test_project_model_equals_mujoco_and_pinocchio(name):
    """M(q) and C qd + G of the project's true arm (adam on the URDF, plus the description's armature) equal
    MuJoCo's mj_fullM and qfrc_bias on the shipped MJCF, and Pinocchio's CRBA and RNEA, to 1e-10 on 1000 random
    states; the nominal model is 0.8 of the rigid-body part with the armature exact."""
    pin = pytest.importorskip("pinocchio")
    robot = get_robot(name)
    qs, qds = random_states(robot, 1000)
    M = np.asarray(jax.vmap(robot.true_arm.mass_matrix)(jnp.asarray(qs)))
    b = np.asarray(jax.vmap(robot.true_arm.bias)(jnp.asarray(qs), jnp.asarray(qds)))
    M0 = np.asarray(jax.vmap(robot.nominal_arm.mass_matrix)(jnp.asarray(qs[:10])))

    m = mujoco.MjModel.from_xml_path(str(DATA / f"{name}.xml"))
    d = mujoco.MjData(m)
    pm = pin.buildModelFromMJCF(str(DATA / f"{name}.xml"))
    pd = pm.createData()
    full = np.zeros((m.nv, m.nv))
    armature = np.diag(m.dof_armature)
    assert np.all(m.dof_armature > 0)
    np.testing.assert_array_equal(np.asarray(robot.true_arm.armature), m.dof_armature)
    np.testing.assert_array_equal(np.asarray(robot.nominal_arm.armature), m.dof_armature)
    for i, (q, qd) in enumerate(zip(qs, qds, strict=True)):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        mujoco.mj_fullM(m, d, full)
        np.testing.assert_allclose(M[i], full, rtol=0, atol=1e-10)
        np.testing.assert_allclose(b[i], d.qfrc_bias, rtol=0, atol=1e-10)
        if i < 200:  # Pinocchio: a third implementation, on the same MJCF
            Mp = pin.crba(pm, pd, q)
            Mp = np.triu(Mp) + np.triu(Mp, 1).T
            np.testing.assert_allclose(M[i], Mp, rtol=0, atol=1e-10)
            np.testing.assert_allclose(b[i], pin.rnea(pm, pd, q, qd, np.zeros(m.nv)), rtol=0, atol=1e-10)
        if i < 10:
            np.testing.assert_allclose(M0[i], 0.8 * (M[i] - armature) + armature, rtol=1e-12, atol=1e-14)


def held_torque_rollout(arm, x0, u, d):
    """The MJX plant over len(u) ticks from x0, u[k] and d[k] held over tick k (one MuJoCo step each)."""
    @jax.jit
    def roll(x0, u, d):
        def body(y, ud):
            y = arm.hold(lambda t: ud[1], 0.0, y, ud[0], arm.timestep)
            return y, y
        return jax.lax.scan(body, x0, (u, d))[1]

    return np.asarray(roll(jnp.asarray(x0), jnp.asarray(u), jnp.asarray(d)))


@pytest.mark.parametrize("name, torque", [("panda", 0.8), ("ur5e", 0.3)])
def test_mjx_plant_equals_mujoco_c(name, torque):
    """2 s of piecewise-constant random torques (and a generalised force) from the same state: MJX and MuJoCo's
    C library on the same model agree to 1e-8 rad. On the Panda the torques drive joints into their limits."""
    robot = get_robot(name)
    arm = mujoco_arm(robot, MuJoCoSettings(), 0.001)
    rng = np.random.default_rng(1)
    steps = 2000
    u_max = np.asarray(robot.u_max)
    u = np.repeat(rng.uniform(-torque, torque, (steps // 50, robot.n)) * u_max, 50, axis=0)
    d = 0.05 * u_max * np.sin(np.arange(steps)[:, None] * 0.01)
    x0 = np.asarray(robot.cases[1])
    ours = held_torque_rollout(arm, x0, u, d)
    theirs = replay(arm.compiled.xml, x0, u, d)
    assert np.all(np.isfinite(ours))
    np.testing.assert_allclose(ours[:, :robot.n], theirs[:, :robot.n], rtol=0, atol=1e-8)
    if name == "panda":  # limits were reached (MuJoCo's limit constraint is soft: within 0.05 rad of one)
        lo, hi = np.array([link.range for link in robot.mujoco_links]).T
        reached = (ours[:, :robot.n].min(0) < lo + 0.05) | (ours[:, :robot.n].max(0) > hi - 0.05)
        assert reached.any(), reached


def test_plant_batch_rows_are_the_compiled_perturbed_models():
    """A batch of perturbed MuJoCo plants (link scales, payload) vmapped in one program: each row equals MuJoCo's C
    library on the model compiled with that row's masses and inertias (friction loss and limits off, whose
    regularisation MuJoCo computes from the compiled nominal model)."""
    robot = get_robot("panda")
    settings = MuJoCoSettings(frictionloss=False, limits=False)
    arm = mujoco_arm(robot, settings, 0.001)
    rng = np.random.default_rng(2)
    scales, payloads = rng.uniform(0.8, 1.2, (3, robot.n)), np.array([0.0, 1.0, 2.0])
    plants = jax.tree.map(lambda a: np.repeat(np.asarray(a)[None], 3, axis=0), arm).scaled(scales, payloads)
    u = np.repeat(rng.uniform(-10, 10, (4, robot.n)), 100, axis=0)
    x0 = np.asarray(robot.cases[2])

    @jax.jit
    @jax.vmap
    def roll(plant):
        def body(y, uk):
            y = plant.hold(lambda t: jnp.zeros(robot.n), 0.0, y, uk, plant.timestep)
            return y, y
        return jax.lax.scan(body, jnp.asarray(x0), jnp.asarray(u))[1]

    ours = np.asarray(roll(plants))
    for i in range(3):
        exact = mujoco_arm(robot, settings, 0.001, link_scale=scales[i], payload=payloads[i])
        theirs = replay(exact.compiled.xml, x0, u, np.zeros_like(u))
        np.testing.assert_allclose(ours[i], theirs, rtol=0, atol=1e-9)
    assert np.abs(ours[0] - ours[2]).max() > 1e-2  # the payload matters


@pytest.fixture(scope="module")
def simulated_panda(tmp_path_factory):
    out = tmp_path_factory.mktemp("panda") / "out"
    code = run_cli(["simulate", "--robot", "panda", "--plant", "mujoco", "--case", "1", "--controller", "ct-pid",
                    "--t1", "0.3", "--noise-q", "1e-4", "--noise-qd", "1e-2", "--out", str(out)])
    return code, out


def test_simulate_on_mujoco_writes_a_model_that_replays(simulated_panda):
    """simulate --plant mujoco writes plant.xml and each MuJoCo step's torque and disturbance: MuJoCo's C library
    replaying them on plant.xml from x0 gives the saved trajectory, and the summary names the engine."""
    code, out = simulated_panda
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plant"]["engine"] == f"MuJoCo {mujoco.__version__} (MJX)"
    assert summary["plant"]["integrator"] == "implicitfast" and summary["plant"]["timestep_s"] == 0.001
    assert summary["digital"]["rate_hz"] == 1000 and summary["digital"]["plant_solver"].startswith("MuJoCo")
    z = np.load(out / "trajectory.npz")
    ctrl, qfrc = z["mujoco_ctrl"], z["mujoco_qfrc_applied"]
    assert ctrl.shape == qfrc.shape == (300, 7)
    assert np.all(np.abs(ctrl) <= np.asarray(summary["robot"]["u_max"]) + 1e-12)
    states = replay((out / "plant.xml").read_text(), np.asarray(summary["x0"]), ctrl, qfrc)
    np.testing.assert_allclose(states[9::10, :7], z["q"][1:], rtol=0, atol=1e-8)


@pytest.mark.parametrize("argv, needle", [
    (["--robot", "two-link"], "robot 'two-link' has no MuJoCo description"),
    (["--robot", "puma560"], "robot 'puma560' has no MuJoCo description"),
    (["--robot", "panda", "--mujoco-timestep", "0.0003"], "does not divide the digital loop's tick"),
    (["--robot", "panda", "--rate", "continuous", "--noise-q", "0.1", "--mujoco-without", "spring"],
     "unknown effect(s) spring"),
])
def test_bad_mujoco_plant_is_refused(argv, needle, tmp_path, capsys):
    base = ["simulate", "--case", "1", "--controller", "sfftac", "--t1", "0.1", "--plant", "mujoco"]
    assert_refused(base + argv + ["--out", str(tmp_path / "out")], tmp_path / "out", capsys, needle)


def test_mujoco_options_need_the_mujoco_plant(tmp_path, capsys):
    argv = ["montecarlo", "--robot", "panda", "--n", "2", "--mujoco-without", "limits", "--out", str(tmp_path / "o")]
    assert_refused(argv, tmp_path / "o", capsys, "--mujoco-without: only with --plant mujoco")


def test_mujoco_plant_without_the_extra_is_refused(tmp_path):
    """Without the mujoco package: one line naming the extra, exit 2, nothing written."""
    import subprocess
    import sys

    out = tmp_path / "out"
    code = ("import sys; sys.modules['mujoco'] = None; from sfftac_jax.cli import main; "
            f"sys.exit(main(['simulate', '--robot', 'panda', '--plant', 'mujoco', '--case', '1', '--controller', "
            f"'sfftac', '--t1', '0.1', '--out', {str(out)!r}]))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 2, run.stderr
    lines = [line for line in run.stderr.splitlines() if "error:" in line]
    assert len(lines) == 1 and "pip install 'sfftac-jax[mujoco]'" in lines[0], run.stderr
    assert "Traceback" not in run.stderr
    assert not out.exists()


def test_envelope_refuses_the_continuous_loop_on_mujoco(tmp_path, capsys):
    argv = ["envelope", "--robot", "panda", "--plant", "mujoco", "--rates", "continuous,1000", "--n", "2",
            "--out", str(tmp_path / "o")]
    assert_refused(argv, tmp_path / "o", capsys, "--rates continuous: not with --plant mujoco")


def test_sim_to_sim_benchmark(tmp_path):
    """benchmarks.sim_to_sim at a tiny size: one row per plant with the table's fields; MuJoCo without the three
    effects the project's plant lacks (damping, friction loss, limits) gives the project's plant's ISE to 2 %
    (the integrator and the timestep remain)."""
    from benchmarks import sim_to_sim

    out = tmp_path / "gap.json"
    code = sim_to_sim.main(["--robot", "ur5e", "--controllers", "ct-pid", "--n", "2", "--t1", "0.2",
                            "--variants", "own plant,without all three", "--out", str(out)])
    assert code == 0
    rows = {r["plant"].strip(): r for r in json.loads(out.read_text())["results"]}
    assert set(rows) == {"own plant", "without all three"}
    for r in rows.values():
        assert {"mean_ise", "settle_p50", "settle_p95", "unsettled", "steady_state_error", "torque_variation"} <= set(r)
    own, bare = rows["own plant"]["mean_ise"], rows["without all three"]["mean_ise"]
    assert own > 0 and abs(bare - own) < 0.02 * own


def test_mujoco_loop_benchmark_peer_computes_the_same_rollouts(tmp_path):
    """benchmarks.mujoco_loop at a tiny size: the peer (MuJoCo's C library, the law in NumPy) and the project's
    MJX loop give the same tracking errors (to 1e-8 rad) and settling times."""
    from benchmarks import mujoco_loop

    out = tmp_path / "loop.json"
    assert mujoco_loop.main(["--robot", "ur5e", "--n", "2", "--t1", "0.1", "--processes", "1", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["settle_equal"] == 2
    assert data["tracking_error_max_abs_difference"] < 1e-8
    assert data["speed_ratio"] > 0


def test_line_search_cap_leaves_the_accelerations(simulated_panda):
    """The shipped models cap the constraint solver's line search (robots/description.LS_ITERATIONS, for MJX's
    speed): along the simulate run's states, torques and disturbance, MuJoCo's accelerations equal those with its
    default line search (50 iterations) to 1e-10."""
    from sfftac_jax.robots.description import LS_ITERATIONS

    code, out = simulated_panda
    xml = (out / "plant.xml").read_text()
    assert f'ls_iterations="{LS_ITERATIONS}"' in xml
    default = mujoco.MjModel.from_xml_string(xml.replace(f' ls_iterations="{LS_ITERATIONS}"', ""))
    capped = mujoco.MjModel.from_xml_string(xml)
    z, summary = np.load(out / "trajectory.npz"), json.loads((out / "summary.json").read_text())
    d = mujoco.MjData(capped)
    d.qpos[:], d.qvel[:] = np.split(np.asarray(summary["x0"]), 2)
    for u, f in zip(z["mujoco_ctrl"], z["mujoco_qfrc_applied"], strict=True):
        d.ctrl[:], d.qfrc_applied[:] = u, f
        d0 = mujoco.MjData(default)
        d0.qpos[:], d0.qvel[:], d0.ctrl[:], d0.qfrc_applied[:] = d.qpos, d.qvel, u, f
        mujoco.mj_forward(default, d0)
        mujoco.mj_step(capped, d)
        np.testing.assert_allclose(d.qacc, d0.qacc, rtol=0, atol=1e-10)
