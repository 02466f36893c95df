"""The optimal-control bound (docs/bound.md): the casadi dynamics against TwoLinkArm, ISE* against
the controllers and an independent SciPy integration, its monotonicity in u_max, refinement,
non-convergence, and the `bound` command's files and error paths."""

import json
import math
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import numpy_reference as ref
import pytest
from scipy.integrate import solve_ivp
from test_cli import assert_refused, files_under, run_cli

from sfftac_jax import PAPER_CASES, PaperDisturbance, PaperReference, TwoLinkArm, paper_closed_loop, simulate
from sfftac_jax.gains import SFFTACGains
from sfftac_jax.metrics import ise
from sfftac_jax.optimal_control import (
    casadi_bias,
    casadi_mass_matrix,
    casadi_reference,
    casadi_vector_field,
    ise_lower_bound,
    plant_parameters,
    rollout,
)
from sfftac_jax.uncertainty import PlantSpread, sample_plants

ca = pytest.importorskip("casadi")

T1 = 1.0
PERTURBED = TwoLinkArm(m1=1.8, m2=0.9, J1=4.0, J2=6.5, l1=1.1, l2=0.7)


def controller_run(name: str, x0, t1: float, u_max: float = 30.0):
    tr = simulate(paper_closed_loop(name, SFFTACGains(u_max=u_max)), jnp.asarray(x0), t1)
    assert bool(tr.success)
    return float(ise(tr.t, tr.z1)), (np.asarray(tr.t), np.asarray(tr.u), np.concatenate([tr.q, tr.qd], axis=1))


@pytest.fixture(scope="module")
def case1():
    """Both controllers and the bound from paper case 1 over T1 = 1 s (u_max = 30)."""
    x0 = np.array(PAPER_CASES[1])
    runs = {name: controller_run(name, x0, T1) for name in ("sfftac", "nsftsmc")}
    return x0, runs, ise_lower_bound(x0, TwoLinkArm(), T1, 30.0, warm_start=[ws for _, ws in runs.values()])


@pytest.mark.parametrize("plant", [TwoLinkArm(), PERTURBED], ids=["true", "perturbed"])
def test_casadi_dynamics_equal_two_link_arm(plant):
    rng = np.random.default_rng(0)
    p = plant_parameters(plant)
    q, qd = ca.SX.sym("q", 2), ca.SX.sym("qd", 2)
    M = ca.Function("M", [q], [casadi_mass_matrix(ca, p, q)])
    b = ca.Function("b", [q, qd], [casadi_bias(ca, p, q, qd)])
    f = casadi_vector_field(ca, plant, "full")
    for _ in range(20):
        qv, qdv, u = rng.uniform(-np.pi, np.pi, 2), rng.uniform(-3, 3, 2), rng.uniform(-30, 30, 2)
        t = rng.uniform(0, 10)
        np.testing.assert_allclose(np.asarray(M(qv)), plant.mass_matrix(jnp.asarray(qv)), rtol=0, atol=1e-12)
        expected_b = plant.coriolis(jnp.asarray(qv), jnp.asarray(qdv)) @ qdv + plant.gravity(jnp.asarray(qv))
        np.testing.assert_allclose(np.asarray(b(qv, qdv)).ravel(), expected_b, rtol=0, atol=1e-12)
        xdot, l = f(t, np.concatenate([qv, qdv]), u)
        qdd = plant.forward_dynamics(jnp.asarray(qv), jnp.asarray(qdv), jnp.asarray(u) + PaperDisturbance()(t))
        np.testing.assert_allclose(np.asarray(xdot).ravel(), np.concatenate([qdv, qdd]), rtol=0, atol=1e-12)
        q_d = np.asarray(PaperReference()(t)[0])
        np.testing.assert_allclose(float(l), np.sum((qv - q_d) ** 2), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(np.asarray(casadi_reference(ca, t)).ravel(), q_d, rtol=0, atol=1e-14)


def test_bound_below_both_controllers(case1):
    _, runs, r = case1
    assert r.converged, r.status
    for name, (ise_ctrl, _) in runs.items():
        assert r.ise_star < ise_ctrl, (name, r.ise_star, ise_ctrl)
    assert np.all(np.abs(r.u) <= 30.0 + 1e-7)


def test_refinement_history_converges(case1):
    _, _, r = case1
    ks = [h[0] for h in r.history]
    assert len(ks) >= 2 and all(b == 2 * a for a, b in zip(ks, ks[1:], strict=False))
    assert all(h[2] == "Solve_Succeeded" for h in r.history)
    assert abs(r.history[-1][1] - r.history[-2][1]) < 5e-3 * r.ise_star
    assert r.ise_star == r.history[-1][1]
    assert [label for label, _, _ in r.starts] == ["warm_start[0]", "warm_start[1]", "zero"]
    assert r.history[0][1] == min(j for _, j, status in r.starts if status == "Solve_Succeeded")
    assert r.u.shape == (ks[-1], 2) and r.q.shape == r.qd.shape == (ks[-1] + 1, 2) and r.t.shape == (ks[-1] + 1,)


def scipy_ise(x0, u, t1: float) -> tuple[float, np.ndarray]:
    """ISE and x(t1) of the piecewise-constant u (K, 2) on the true plant of numpy_reference (the
    slow disturbance terms, as the bound keeps them), by DOP853 at rtol 1e-12 one interval at a time."""

    def rhs(t, y, uk):
        q, qd = y[:2], y[2:4]
        d = ref.disturbance(t) - 0.5 * np.sin(200 * np.pi * t)
        tau = uk + d - ref.coriolis(q, qd, ref.TRUE_MASSES) @ qd - ref.gravity(q, ref.TRUE_MASSES)
        qdd = ref.inv2(ref.mass_matrix(q, ref.TRUE_MASSES)) @ tau
        return np.concatenate([qd, qdd, [np.sum((q - ref.reference(t)[0]) ** 2)]])

    K = u.shape[0]
    y = np.concatenate([x0, [0.0]])
    for k in range(K):
        sol = solve_ivp(rhs, (k * t1 / K, (k + 1) * t1 / K), y, args=(u[k],), method="DOP853", rtol=1e-12, atol=1e-12)
        y = sol.y[:, -1]
    return y[4], y[:4]


def test_ise_matches_an_independent_integration(case1):
    x0, _, r = case1
    J, x1 = scipy_ise(x0, r.u, T1)
    assert abs(J - r.ise_star) < 1e-6 * J
    np.testing.assert_allclose(x1, np.concatenate([r.q[-1], r.qd[-1]]), atol=1e-6)
    xs, J_rollout = rollout(TwoLinkArm(), x0, r.u, T1)
    np.testing.assert_allclose(xs, np.concatenate([r.q, r.qd], axis=1), atol=1e-7)
    assert abs(J_rollout - r.ise_star) < 1e-9 * J


def test_bound_rises_when_u_max_falls(case1):
    x0, _, r30 = case1
    _, ws = controller_run("sfftac", x0, T1, u_max=10.0)
    r10 = ise_lower_bound(x0, TwoLinkArm(), T1, 10.0, warm_start=ws)
    assert r10.converged, r10.status
    assert r10.ise_star > 1.05 * r30.ise_star
    assert np.max(np.abs(r10.u)) <= 10.0 + 1e-7


def test_bound_uses_the_plant_it_is_given():
    """Each plant's optimal torque does better on it than the other plant's optimal torque."""
    x0, t1 = np.array(PAPER_CASES[2]), 0.5
    plants = (TwoLinkArm(), PERTURBED)
    results = [ise_lower_bound(x0, p, t1, 30.0) for p in plants]
    assert all(r.converged for r in results)
    assert abs(results[0].ise_star - results[1].ise_star) > 1e-3 * results[0].ise_star
    for plant, own, other in ((plants[0], *results), (plants[1], *results[::-1])):
        assert rollout(plant, x0, own.u, t1)[1] == pytest.approx(own.ise_star, rel=1e-9)
        assert rollout(plant, x0, other.u, t1)[1] > own.ise_star


def test_non_convergence_is_reported_not_raised():
    r = ise_lower_bound(np.array(PAPER_CASES[1]), TwoLinkArm(), 0.5, 30.0, ipopt={"max_iter": 2})
    assert not r.converged and math.isnan(r.ise_star)
    assert "Maximum_Iterations_Exceeded" in r.status


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        (dict(x0=[np.nan, 0, 0, 0]), "finite"),
        (dict(x0=[0, 0, 0]), "4 finite numbers"),
        (dict(u_max=0.0), "u_max"),
        (dict(u_max=math.inf), "u_max"),
        (dict(disturbance="half"), "disturbance"),
    ],
)
def test_infeasible_problems_raise(kwargs, needle):
    args = {"x0": PAPER_CASES[1], "u_max": 30.0, **kwargs}
    with pytest.raises(ValueError, match=needle):
        ise_lower_bound(args.pop("x0"), TwoLinkArm(), 0.5, **args)


def test_cli_writes_documented_fields(tmp_path):
    ics = tmp_path / "ics.npy"
    np.save(ics, np.array([PAPER_CASES[2], [0.3, -1.0, 0.5, -0.5]]))
    out = tmp_path / "out"
    # T1 as in case1, so that the controllers' rollouts reuse its compiled solve.
    assert run_cli(["bound", "--ics", str(ics), "--t1", str(T1), "--no-jit", "--no-progress", "--out", str(out)]) == 0
    assert sorted(p.name for p in files_under(out)) == ["bound.npz", "summary.json"]
    z = np.load(out / "bound.npz")
    N, K = 2, z["u"].shape[1]
    assert z["x0"].shape == (N, 4) and z["ise_star"].shape == (N,) and z["converged"].dtype == bool
    assert z["t"].shape == (K + 1,) and z["t"][-1] == pytest.approx(T1)
    assert z["q"].shape == z["qd"].shape == (N, K + 1, 2)
    np.testing.assert_allclose(z["q"][:, 0], z["x0"][:, :2])
    assert np.all(z["converged"])
    for name in ("sfftac", "nsftsmc"):
        assert np.all(z[f"{name}_ratio"] > 1.0)
        np.testing.assert_allclose(z[f"{name}_ratio"], z[f"{name}_ise"] / z["ise_star"])
    # The stored torque, integrated again, gives the stored ISE*.
    for i in range(N):
        _, J = rollout(TwoLinkArm(), z["x0"][i], z["u"][i], T1)
        assert J == pytest.approx(z["ise_star"][i], rel=1e-4)
    s = json.loads((out / "summary.json").read_text())
    assert s["n"] == N and s["n_converged"] == N and s["n_not_converged"] == 0
    assert s["settings"]["t1"] == T1 and s["settings"]["u_max"] == 30.0 and s["settings"]["disturbance"] == "slow"
    # bound.npz records them too, for the tuner's optimality gap, which uses a bound only at its own settings
    assert (float(z["t1"]), float(z["u_max"]), str(z["disturbance"])) == (T1, 30.0, "slow")
    from tuning import gap

    assert gap.settings_mismatch(gap.load_bound(out / "bound.npz"), T1, 30.0) is None
    assert s["mean_ise_star"] == pytest.approx(float(np.mean(z["ise_star"])))
    row = s["states"][0]
    assert {"x0", "ise_star", "converged", "status", "history", "solve_s", "sfftac_ise", "nsftsmc_ratio"} <= set(row)
    assert [start["start"] for start in row["starts"]] == ["sfftac", "nsftsmc", "zero torque"]


def test_cli_bounds_each_state_on_its_own_true_plant(tmp_path):
    ics = tmp_path / "ics.npy"
    np.save(ics, np.array([PAPER_CASES[2], PAPER_CASES[2]]))
    out = tmp_path / "out"
    argv = ["bound", "--ics", str(ics), "--t1", str(T1), "--no-jit", "--no-progress", "--plant-spread", "0.3",
            "--payload", "0:0.5", "--plant-seed", "4", "--out", str(out)]
    assert run_cli(argv) == 0
    z = np.load(out / "bound.npz")
    plants = sample_plants(jax.random.PRNGKey(4), 2, PlantSpread(0.3, (0.0, 0.5)))
    for f in ("m1", "m2", "J1", "J2", "l1"):
        np.testing.assert_array_equal(z[f"plant_{f}"], np.asarray(getattr(plants, f)))
    # the same state on two different plants: two different bounds, each that of its plant
    assert abs(z["ise_star"][0] - z["ise_star"][1]) > 1e-4 * z["ise_star"][0]
    for i in range(2):
        plant = TwoLinkArm(**{f: float(z[f"plant_{f}"][i]) for f in ("l1", "l2", "m1", "m2", "J1", "J2", "g")})
        _, J = rollout(plant, z["x0"][i], z["u"][i], T1)
        assert J == pytest.approx(z["ise_star"][i], rel=1e-4)
        assert z["sfftac_ratio"][i] > 1.0 and z["nsftsmc_ratio"][i] > 1.0
    s = json.loads((out / "summary.json").read_text())
    assert s["settings"]["plants"]["plant_spread"] == 0.3 and s["settings"]["plants"]["seed"] == 4
    assert s["states"][1]["plant"]["m1"] == pytest.approx(float(z["plant_m1"][1]))


def test_cli_reports_a_state_that_did_not_converge(tmp_path):
    out = tmp_path / "out"
    argv = ["bound", "--t1", str(T1), "--rel-tol", "1e-12", "--max-refinements", "1", "--no-jit", "--no-progress"]
    assert run_cli([*argv, "--out", str(out)]) == 0
    z = np.load(out / "bound.npz")
    assert not z["converged"].any() and np.all(np.isnan(z["ise_star"])) and np.all(np.isnan(z["sfftac_ratio"]))
    s = json.loads((out / "summary.json").read_text())
    assert s["n_converged"] == 0 and s["not_converged"] == [0, 1] and s["mean_ise_star"] is None
    assert all("still moved" in row["status"] and row["ise_star"] is None for row in s["states"])


@pytest.mark.parametrize(
    "argv, needles",
    [
        (["--u-max", "0"], ["--u-max"]),
        (["--u-max", "inf"], ["--u-max"]),
        (["--t1", "0.123"], ["--t1", "multiple"]),
        (["--ics", "MALFORMED"], ["--ics", "shape"]),
        (["--ics", "NAN"], ["--ics", "NaN"]),
        (["--rel-tol", "2"], ["--rel-tol"]),
        (["--plant-spread", "1"], ["--plant-spread", "[0, 1)"]),
        (["--payload", "0.5:0.1"], ["--payload", "reversed"]),
        (["--ics", "HUGE"], ["above 100", "first row 1"]),
    ],
)
def test_cli_bad_input(tmp_path, capsys, argv, needles):
    np.save(tmp_path / "bad.npy", np.zeros((3, 5)))
    np.save(tmp_path / "nan.npy", np.array([[0.0, np.nan, 0.0, 0.0]]))
    np.save(tmp_path / "huge.npy", np.array([[1.0, 0.5, 0.0, 0.0], [0.0, 0.0, 1e5, 0.0]]))
    files = {"MALFORMED": "bad.npy", "NAN": "nan.npy", "HUGE": "huge.npy"}
    argv = [str(tmp_path / files[a]) if a in files else a for a in argv]
    out = tmp_path / "out"
    assert_refused(["bound", *argv, "--out", str(out)], out, capsys, *needles)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="jit needs gcc")
def test_jit_gives_the_same_bound():
    # One grid of one-RK4-step intervals: the compile time grows with the unrolled substeps.
    kw = dict(coarsest_dt=0.01, max_refinements=0)
    plain, compiled = (ise_lower_bound(PAPER_CASES[1], TwoLinkArm(), 0.2, 30.0, jit=jit, **kw) for jit in (False, True))
    assert compiled.history[-1][2] == "Solve_Succeeded"
    assert compiled.history[-1][1] == pytest.approx(plain.history[-1][1], rel=1e-9)


def test_cli_without_casadi(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "casadi", None)
    out = tmp_path / "out"
    line = assert_refused(["bound", "--t1", "0.5", "--out", str(out)], out, capsys)
    assert line == 'error: the bound command needs casadi: pip install -e ".[bound]"'
    assert not out.exists()


def test_simulator_does_not_import_casadi():
    code = "import sys, sfftac_jax, sfftac_jax.cli; sfftac_jax.cli.build_parser(); print('casadi' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == (
        "False"
    )
