"""The controller registry and the classic baselines.

Each classic law is checked against its independent NumPy form (tests/numpy_reference.py) and against
the error dynamics it must produce on the nominal plant; a test-only controller, registered here and
nowhere else, runs through `simulate`, `montecarlo` and the tuner, which proves that adding a controller
touches only its own file and one registry line.
"""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpy_reference as ref
import pytest
from jaxtyping import ArrayLike

from sfftac_jax.cli import main
from sfftac_jax.closed_loop import ClosedLoop, paper_closed_loop
from sfftac_jax.controllers import (
    AbstractController,
    ControlOutput,
    controller_names,
    get_controller,
    load_params,
    register_controller,
)
from sfftac_jax.controllers.registry import unregister_controller
from sfftac_jax.disturbance import PaperDisturbance
from sfftac_jax.gains import SFFTACGains
from sfftac_jax.parameters import POSITIVE, GainsError
from sfftac_jax.plant import paper_nominal_arm
from sfftac_jax.reference import PaperReference
from sfftac_jax.simulate import simulate

CLASSIC = ("ct-pd", "ct-pid", "pd-gravity")


def test_registry_lists_every_controller_and_names_the_choices():
    assert {"sfftac", "nsftsmc", *CLASSIC} <= set(controller_names())
    with pytest.raises(ValueError, match="unknown controller 'pid'; choose one of: sfftac, nsftsmc"):
        get_controller("pid")
    with pytest.raises(ValueError, match="already registered"):
        class Other(get_controller("ct-pd")):
            name = "ct-pd"
        register_controller(Other)


def test_state_layout_follows_the_controller():
    sizes = {name: paper_closed_loop(name).state_size for name in controller_names()}
    assert sizes["sfftac"] == 7 and sizes["ct-pid"] == 6
    assert sizes["nsftsmc"] == sizes["ct-pd"] == sizes["pd-gravity"] == 4


@pytest.mark.parametrize("name", CLASSIC)
def test_classic_laws_match_numpy(name):
    cls = get_controller(name)
    p = cls.params_class()
    ctrl = cls(params=p, nominal=paper_nominal_arm())
    rng = np.random.default_rng(4)
    for _ in range(10):
        t = rng.uniform(0, 5)
        q, qd, s = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2)
        ref_t = PaperReference()(jnp.asarray(t))
        own = s if cls.state_size(ctrl, 2) else jnp.zeros(0)
        out = ctrl(jnp.asarray(t), jnp.asarray(q), jnp.asarray(qd), jnp.asarray(own), ref_t, True)
        if name == "ct-pd":
            v, s_dot = ref.ct_pd_law(t, q, qd, 25.0, 10.0), np.zeros(0)
        elif name == "ct-pid":
            v, s_dot = ref.ct_pid_law(t, q, qd, s, 48.0, 12.0, 64.0, 2.0)
        else:
            v, s_dot = ref.pd_gravity_law(t, q, qd, 100.0, 20.0), np.zeros(0)
        np.testing.assert_allclose(out.v, v, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.state_dot, s_dot, rtol=1e-12, atol=1e-12)


def nominal_loop(name, params):
    """The controller on its own nominal model, no disturbance, no saturation: the textbook error dynamics."""
    return ClosedLoop(plant=paper_nominal_arm(), controller=get_controller(name)(params=params,
                      nominal=paper_nominal_arm()), reference=PaperReference(),
                      disturbance=PaperDisturbance(scale=0.0), saturation=False)


def test_computed_torque_pd_gives_its_error_dynamics_on_the_nominal_plant():
    # e'' + 10 e' + 25 e = 0: e(t) = (e0 + (ed0 + 5 e0) t) exp(-5 t), joint by joint.
    x0 = np.array([0.3, -0.7, 0.5, 0.2])
    traj = simulate(nominal_loop("ct-pd", get_controller("ct-pd").params_class()), x0, 2.0)
    e0 = x0[:2] - ref.reference(0.0)[0]
    ed0 = x0[2:] - ref.reference(0.0)[1]
    t = np.asarray(traj.t)[:, None]
    np.testing.assert_allclose(traj.z1, (e0 + (ed0 + 5 * e0) * t) * np.exp(-5 * t), atol=1e-7)


def test_computed_torque_pid_integral_removes_a_constant_disturbance():
    # On the nominal plant a constant torque offset leaves a PD with a steady error and the PID with none.
    class Offset(eqx.Module):
        scale: float = 1.0

        def __call__(self, t):
            return jnp.array([3.0, -2.0]) * self.scale

    def final_error(name):
        loop = eqx.tree_at(lambda lp: lp.disturbance, nominal_loop(name, get_controller(name).params_class()),
                           Offset())
        return float(np.max(np.abs(simulate(loop, np.zeros(4), 8.0).z1[-1])))

    assert final_error("ct-pd") > 1e-2
    assert final_error("ct-pid") < 1e-5


def test_pid_anti_windup_cuts_the_overshoot_after_saturation():
    # A large initial error saturates the actuator for a while; without back-calculation (kaw -> 0) the
    # integral winds up and the joint overshoots far more.
    params = get_controller("ct-pid").params_class()

    def overshoot(kaw):
        loop = paper_closed_loop("ct-pid", eqx.tree_at(lambda p: p.kaw, params, kaw))
        z1 = np.asarray(simulate(loop, np.array([-2.5, 2.5, 0.0, 0.0]), 6.0).z1)
        return np.max(np.abs(z1[300:]))  # after 3 s

    assert overshoot(2.0) < 0.5 * overshoot(1e-9)


def test_gains_file_names_its_controller(tmp_path):
    path = tmp_path / "pd.json"
    path.write_text(json.dumps({"controller": "ct-pd", "kp": 30.0}))
    name, params = load_params(path)
    assert name == "ct-pd" and float(params.kp) == 30.0 and float(params.kd) == 10.0
    with pytest.raises(GainsError, match="holds ct-pd parameters, not sfftac's"):
        load_params(path, "sfftac")
    path.write_text(json.dumps({"controller": "ct-pd", "kp": -1.0}))
    with pytest.raises(GainsError, match=r"gain 'kp' = -1.0 is outside its admissible range \(0, inf\)"):
        load_params(path)
    path.write_text(json.dumps({"controller": "nope"}))
    with pytest.raises(GainsError, match="unknown controller 'nope'"):
        load_params(path)
    path.write_text(json.dumps({"k1": 2.0}))  # no "controller": SFFTAC, as every earlier file
    name, params = load_params(path)
    assert name == "sfftac" and isinstance(params, SFFTACGains)


def test_simulate_refuses_another_controllers_gains(tmp_path, capsys):
    path = tmp_path / "pd.json"
    path.write_text(json.dumps({"controller": "ct-pd"}))
    out = tmp_path / "out"
    assert main(["simulate", "--case", "1", "--controller", "ct-pid", "--gains", str(path), "--t1", "0.1",
                 "--out", str(out)]) == 2
    assert "holds ct-pd parameters, not ct-pid's" in capsys.readouterr().err
    assert not out.exists()


# ---- a controller that exists only in this file ---------------------------------------------------


class DampedParams(eqx.Module):
    kd: ArrayLike = 20.0
    u_max: ArrayLike = 30.0


class GravityDamper(AbstractController):
    """A test-only law with one own state: v = G0(q) - kd ed - 10 s, s' = e (a crude PI-D)."""

    params: DampedParams
    nominal: object

    name = "test-damper"
    label = "test-only damper"
    params_class = DampedParams
    admissible = {"kd": POSITIVE, "u_max": POSITIVE}
    tunable = ("kd",)

    def state_size(self, n):
        return n

    def __call__(self, t, q, qd, s, ref_t, saturation):
        e, ed = q - ref_t[0], qd - ref_t[1]
        v = self.nominal.gravity(q) - self.params.kd * ed - 40.0 * e - 10.0 * s
        return ControlOutput(v=v, state_dot=e, z2=ed)


@pytest.fixture
def damper():
    register_controller(GravityDamper)
    yield GravityDamper
    unregister_controller(GravityDamper.name)


def test_a_new_controller_runs_through_simulate_montecarlo_and_the_tuner(damper, tmp_path):
    assert main(["simulate", "--case", "1", "--controller", "test-damper", "--t1", "0.5",
                 "--out", str(tmp_path / "sim")]) == 0
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["controller"] == "test-damper" and summary["gains"] == {"kd": 20.0, "u_max": 30.0}
    assert "bounds" not in summary  # no certificate
    assert main(["montecarlo", "--n", "4", "--t1", "0.5", "--controller", "test-damper", "--no-progress",
                 "--out", str(tmp_path / "mc")]) == 0
    mc = json.loads((tmp_path / "mc" / "summary.json").read_text())
    assert mc["controllers"] == ["test-damper"] and "settle_time_p50" in mc["test-damper"]
    npz = np.load(tmp_path / "mc" / "montecarlo.npz")
    loop = paper_closed_loop("test-damper")
    lone = simulate(loop, jnp.asarray(npz["x0"][1]), 0.5)
    np.testing.assert_allclose(npz["test-damper_ise"][1], np.trapezoid(np.sum(np.asarray(lone.z1) ** 2, 1),
                               np.asarray(lone.t)), rtol=1e-6)

    from tuning import optimize_gains

    out = tmp_path / "tune"
    assert optimize_gains.main(["--controller", "test-damper", "--iters", "1", "--batch", "1", "--horizon", "0.3",
                                "--heldout", "2", "--heldout-t1", "0.5", "--eval-every", "1", "--no-deployment",
                                "--test", "0", "--rate", "continuous", "--out", str(out)]) == 0
    gains = json.loads((out / "gains.json").read_text())
    assert gains["controller"] == "test-damper" and set(gains) == {"controller", "kd", "u_max"}
    report = json.loads((out / "report.json").read_text())
    assert report["certificate"].startswith("none") and "t_max_within_paper" not in report["targets"]
    assert "bounds" not in report["after"]
    # The file it wrote is read back as the new controller's by every command.
    assert load_params(out / "gains.json", "test-damper")[1].kd > 0


def test_max_t_max_is_refused_without_a_certificate(tmp_path, capsys):
    from tuning import optimize_gains

    out = tmp_path / "tune"
    assert optimize_gains.main(["--controller", "ct-pd", "--max-t-max", "10", "--out", str(out)]) == 2
    assert "has no fixed-time certificate" in capsys.readouterr().err
    assert not out.exists()


def test_tuned_classic_gradient_matches_finite_differences():
    """The tuner's forward-mode gradient through a classic controller, against central differences."""
    import diffrax

    from sfftac_jax.simulate import SolverConfig
    from tuning.objective import CostWeights, rollout_cost
    from tuning.params import Reparam

    cls = get_controller("ct-pid")
    rp = Reparam(cls.params_class(), controller=cls)
    loop = paper_closed_loop("ct-pid", rp.base)
    # Near the reference's start, so that the actuator never clips (a clip's switch converges only to first order).
    x0, plant = jnp.array([0.3, 1.8, 0.0, 0.0]), loop.plant
    weights = CostWeights()
    fine = SolverConfig(solver=diffrax.Tsit5(), rtol=1e-12, atol=1e-12, dt=1e-4, max_steps=400_000,
                        adjoint=diffrax.ForwardMode())

    def cost(th, solver):
        return rollout_cost(rp.apply(th, loop), x0, plant, 1.0, weights, solver)[0]

    theta = jnp.asarray(rp.start())
    grad = jax.jacfwd(lambda th: cost(th, fine))(theta)
    fine_cost = jax.jit(lambda th: cost(th, fine))
    h = 1e-5
    for i in range(rp.size):
        e = np.eye(rp.size)[i] * h
        fd = (fine_cost(theta + e) - fine_cost(theta - e)) / (2 * h)
        np.testing.assert_allclose(grad[i], fd, rtol=1e-4, atol=1e-9)
