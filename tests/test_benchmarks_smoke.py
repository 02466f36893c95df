"""Each benchmark script at a tiny size: it runs, and its JSON holds the fields RESULTS.md is built from.

No test asserts a time. The NumPy and Numba models that the side-by-side benchmark compares with are
checked against the project's vector field here, since a benchmark against a different system would
be meaningless.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import (
    accuracy,
    copies,
    digital,
    gradient_cost,
    profile_step,
    robots,
    side_by_side,
    throughput,
    tuner,
    tuner_step,
    validate_tier,
)
from benchmarks.model_casadi import cvodes_final_states, vector_field_function
from benchmarks.model_numba import lsoda_final_states, rk4_batch
from benchmarks.model_numba import vector_field as numba_vector_field
from benchmarks.model_numpy import loop_parameters
from benchmarks.model_numpy import vector_field as numpy_vector_field
from sfftac_jax.closed_loop import paper_closed_loop
from sfftac_jax.simulate import RK4, SolverConfig, simulate

MACHINE_KEYS = {"date", "cpu", "cores", "jax_devices", "versions", "load_average_at_start"}


def run(module, tmp_path, *argv):
    out = tmp_path / "out.json"
    rc = module.main([*map(str, argv), "--out", str(out)])
    data = json.loads(out.read_text())
    assert MACHINE_KEYS <= set(data["machine"])
    assert data["machine"]["versions"]["jax"] == jax.__version__
    return rc, data


@pytest.mark.parametrize("module", [throughput, side_by_side, gradient_cost, accuracy, tuner, profile_step, robots,
                                    digital, tuner_step, validate_tier, copies])
def test_help(module, capsys):
    with pytest.raises(SystemExit) as e:
        module.main(["--help"])
    assert e.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_models_match_the_project_vector_field():
    loop = paper_closed_loop()
    P = loop_parameters(loop)
    rng = np.random.default_rng(1)
    out = np.empty(7)
    for _ in range(20):
        x = rng.uniform(-2, 2, 7)
        x[4] = abs(x[4])
        t = rng.uniform(0, 10)
        expected = np.asarray(loop.vector_field(jnp.asarray(t), jnp.asarray(x)))
        numba_vector_field(t, x, P, out)
        np.testing.assert_allclose(numpy_vector_field(t, x, P), expected, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12)


def test_casadi_model_matches_the_project_vector_field():
    loop = paper_closed_loop()
    P = loop_parameters(loop)
    f = vector_field_function()
    rng = np.random.default_rng(2)
    for _ in range(20):
        x = rng.uniform(-2, 2, 7)
        x[4] = abs(x[4])
        t = rng.uniform(0, 10)
        expected = np.asarray(loop.vector_field(jnp.asarray(t), jnp.asarray(x)))
        np.testing.assert_allclose(np.asarray(f(t, x, P)).ravel(), expected, rtol=1e-12, atol=1e-12)


def test_cvodes_and_lsoda_match_the_project():
    # Final states over 0.2 s from two states, mapped over 2 threads, against ACCURATE.
    loop = paper_closed_loop()
    P = loop_parameters(loop)
    x0s = np.array([[1.0, 0.5, 0.0, 0.0], [-0.5, 2.0, 0.3, -0.2]])
    expected = np.array([np.asarray(simulate(loop, x0, 0.2).q[-1]) for x0 in x0s])
    for method in ("bdf", "adams"):
        y = cvodes_final_states(x0s, P, 0.2, threads=2, method=method, rtol=1e-10)
        np.testing.assert_allclose(y[:, :2], expected, rtol=0, atol=1e-6)
    y, nst, nfe, _ = lsoda_final_states(np.hstack([x0s, np.zeros((2, 3))]), P, 0.2, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(y[:, :2], expected, rtol=0, atol=1e-6)
    assert np.all(nst > 0) and np.all(nfe >= nst)


def test_numba_rk4_matches_the_project_rk4():
    loop = paper_closed_loop()
    x0 = np.array([1.0, 0.5, 0.0, 0.0])
    traj = simulate(loop, x0, 0.1, solver=SolverConfig(solver=RK4(), dt=1e-3))
    y = rk4_batch(np.concatenate([x0, np.zeros(3)])[None], loop_parameters(loop), 0.1, 100)
    np.testing.assert_allclose(y[0, :2], np.asarray(traj.q[-1]), rtol=0, atol=1e-12)


def test_digital_peers_compute_the_projects_rollouts(tmp_path):
    # The Numba and CasADi digital loops against the project's, row by row, with the project's noise: over 0.3 s
    # (before round-off is amplified) the same q grid, ISE and torque variation. The jit method needs gcc.
    rc, data = run(digital, tmp_path, "--n", 3, "--t1", 0.3, "--repeats", 1, "--methods", "project,numba,casadi",
                   "--casadi-subset", 2)
    # (--casadi-subset cuts the virtual machine's rows only)
    assert rc == 0
    rows = {r["method"].split()[0].rstrip(","): r for r in data["results"]}
    assert set(rows) == {"project", "Numba", "CasADi"} and rows["CasADi"]["states_run"] == 2
    for name in ("Numba", "CasADi"):
        r = rows[name]
        assert r["max_abs_q_final_diff_rad"] < 1e-9 and r["max_rel_ise_diff"] < 1e-9
        assert r["max_rel_torque_variation_diff"] < 1e-9
        assert r["project_speedup"] == pytest.approx(rows["project"]["rollouts_per_s"] / r["rollouts_per_s"])
    assert data["config"]["samples_per_rollout"] == 301 and data["config"]["substeps"] == 2


def test_digital_refuses_a_rate_off_the_save_grid(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        digital.main(["--rate", "250", "--out", str(tmp_path / "x.json")])
    assert e.value.code == 2 and "multiple of 100 Hz" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_throughput(tmp_path):
    # 3 rollouts over 2 devices: the padding path (one compile per repeat; 1 device is the same code).
    rc, data = run(throughput, tmp_path, "--batch-sizes", "3", "--devices", "all", "--t1", 0.05, "--repeats", 2)
    assert rc == 0
    rows = data["results"]
    assert [(r["batch"], r["devices"]) for r in rows] == [(3, len(jax.devices()))]
    for r in rows:
        assert len(r["run_s"]) == 2 and r["best_s"] == min(r["run_s"])
        assert len(r["compile_s"]) == 2 and r["min_compile_s"] > 0 and r["all_success"]
        assert r["rollouts_per_s"] == pytest.approx(3 / r["best_s"])


def test_side_by_side(tmp_path):
    # RK4 at dt = 5e-3 is far too coarse for the boundary layer of rho: the accuracy check must catch it.
    rc, data = run(side_by_side, tmp_path, "--n", 3, "--t1", 0.05, "--scipy-subset", 1, "--numba-dt", 5e-3,
                   "--repeats", 1, "--tol-final", 1e-8, "--project-solvers", "accurate", "--cvodes-rtols", "1e-6,1e-12",
                   "--cvodes-methods", "bdf", "--lsoda-subset", 2, "--lsoda-rtols", "1e-12", "--stats-sample", 1,
                   "--rounds", 3)
    rows = {r["method"].split()[0]: r for r in data["results"]}
    assert set(rows) == {"project", "numba", "scipy", "CasADi", "SciPy"}
    # Rounds 2 and 3 repeat the project's tier and the table's accurate CVODES row (not the inaccurate 1e-6 one).
    labels = {f"{rows[m]['method']} ({rows[m]['setting']})" for m in ("project", "CasADi")}
    assert [r["round"] for r in data["rounds"]] == [2, 3]
    for r in data["rounds"]:
        assert set(r["rollouts_per_s"]) == set(r["x_cvodes"]) == labels
        assert all(v > 0 for v in r["rollouts_per_s"].values()) and 1.0 in r["x_cvodes"].values()
    assert rc == 1 and not data["accuracy_met"]
    assert rows["project"]["accurate"] and rows["scipy"]["accurate"] and not rows["numba"]["accurate"]
    assert rows["scipy"]["states_run"] == 1 and rows["numba"]["states_run"] == 3 and rows["SciPy"]["states_run"] == 2
    # CVODES at 1e-6 misses 1e-8 rad: kept as an attempt, and the row is the next tolerance, which meets it.
    assert [a["setting"].split("=")[-1].split(",")[0] for a in data["attempts"]] == ["1e-06"]
    assert rows["CasADi"]["accurate"] and "1e-12" in rows["CasADi"]["setting"] and rows["CasADi"]["x_cvodes"] == 1.0
    assert rows["project"]["steps_per_rollout"] > 0 and rows["CasADi"]["rhs_per_rollout"] > 0
    for r in rows.values():
        assert len(r["final_errors"]) == r["states_run"] and r["max_final_error"] == max(r["final_errors"])
        assert r["extrapolated_s"] == pytest.approx(r["best_s"] * 3 / r["states_run"])
    assert rows["project"]["max_final_error"] <= 1e-8 < rows["numba"]["max_final_error"]
    assert rows["project"]["project_speedup"] == 1.0
    assert len(data["x0"]) == 3


def test_side_by_side_work_precision_measures_every_tolerance(tmp_path):
    png = tmp_path / "wp.png"
    rc, data = run(side_by_side, tmp_path, "--n", 2, "--t1", 0.05, "--scipy-subset", 1, "--numba-dt", 5e-3,
                   "--repeats", 1, "--tol-final", 1e-8, "--project-solvers", "accurate",
                   "--cvodes-rtols", "1e-12,1e-6,1e-9", "--cvodes-methods", "bdf", "--lsoda-subset", 1,
                   "--lsoda-rtols", "1e-6,1e-12", "--stats-sample", 1, "--work-precision", png)
    assert rc == 0 and not data["accuracy_met"]  # RK4 misses: a point of the sweep, not a failure
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    points = data["results"] + data["attempts"]
    cvodes = sorted(r["setting"] for r in points if r["method"].startswith("CasADi"))
    assert len(cvodes) == 3 and len([r for r in points if r["method"].startswith("SciPy LSODA")]) == 2
    # The table's row is still the loosest accurate tolerance; the others are the sweep's points.
    (row,) = [r for r in data["results"] if r["method"].startswith("CasADi")]
    assert "1e-09" in row["setting"] and row["accurate"]
    assert {side_by_side.family(r) for r in points} >= {"project ACCURATE (Tsit5)", "CasADi + CVODES BDF"}


def test_side_by_side_bad_numba_step_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out.json"
    with pytest.raises(SystemExit) as e:
        side_by_side.main(["--n", "2", "--t1", "0.05", "--numba-dt", "3e-3", "--out", str(out)])
    assert e.value.code == 2
    assert "--numba-dt 0.003 does not divide --t1 0.05" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("text, message", [(None, "does not exist"), ('{"k1": -1.0}', "k1")])
def test_validate_tier_bad_gains_exit_2_and_write_nothing(tmp_path, capsys, text, message):
    gains, out = tmp_path / "gains.json", tmp_path / "out.json"
    if text is not None:
        gains.write_text(text)
    with pytest.raises(SystemExit) as e:
        validate_tier.main(["--gains", str(gains), "--n", "2", "--out", str(out)])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_validate_tier_verdict_reads_every_criterion():
    args = validate_tier.build_parser().parse_args(["--settle-fraction", "1"])
    ref = {"settle_time": np.array([1.0, 2.0, np.inf]), "ise": np.array([1.0, 2.0, 4.0]),
           "final_error": np.zeros((3, 2)), "success": np.ones(3, bool)}
    same = validate_tier.compare(ref, ref, args)
    assert same["passes"] and same["ise_rel_states_above"] == {"1e-05": 0, "3e-05": 0, "5e-05": 0, "0.0001": 0}
    worse = {**ref, "ise": np.array([1.0, 2.0 * (1 + 4e-5), 4.0 * (1 + 2e-4)])}
    r = validate_tier.compare(ref, worse, args)
    assert not r["passes"] and r["ise_worst_states"][:2] == [2, 1]
    assert r["ise_rel_states_above"] == {"1e-05": 2, "3e-05": 2, "5e-05": 1, "0.0001": 1}
    moved = {**ref, "settle_time": np.array([1.0, 2.01, np.inf])}
    r = validate_tier.compare(ref, moved, args)
    assert not r["passes"] and r["settle_different_states"] == [1]
    off = {**ref, "final_error": np.full((3, 2), 2e-6)}
    assert not validate_tier.compare(ref, off, args)["passes"]


def test_copies(tmp_path):
    rc, data = run(copies, tmp_path, "--n", "3", "--row", "2", "--copies", "3", "--tier", "fast", "--t1", "0.05")
    r = data["results"]
    assert rc == 0 and sum(v["copies"] for v in r["ise_values"]) == 3
    assert all(abs(v["rel_to_reference"]) < 1e-3 for v in r["ise_values"])  # RK4 at 2e-4 over 0.05 s
    assert r["ise_rel_spread"] >= 0 and r["final_q_spread"] < 1e-9


def test_copies_bad_row_or_tolerance_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out.json"
    with pytest.raises(SystemExit) as e:
        copies.main(["--n", "4", "--row", "4", "--out", str(out)])
    assert e.value.code == 2
    assert "--row must lie in 0..3" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit) as e:  # RK4's fixed step would ignore the tolerance
        copies.main(["--tier", "fast", "--rtol", "1e-7", "--out", str(out)])
    assert e.value.code == 2 and "--rtol: the fast tier has a fixed step" in capsys.readouterr().err
    assert not out.exists()


def test_validate_tier_passes_and_fails_by_its_criteria(tmp_path, capsys):
    # FAST (RK4 2e-4) against ACCURATE over 0.05 s: no state settles (inf on both sides counts as identical), the
    # ISEs agree to ~1e-4 and q(t1) to ~1e-9 rad. The second run (the same compiles) asks for more than RK4 gives.
    common = ("--tier", "fast", "--n", 3, "--controllers", "sfftac", "--t1", 0.05)
    rc, data = run(validate_tier, tmp_path, *common, "--ise-rtol", 1e-2)
    (row,) = data["results"]
    assert rc == 0 and data["passes"] and row["passes"] and row["all_success"]
    assert row["settle_identical_fraction"] == 1.0 and 0 < row["ise_max_rel_difference"] < 1e-2
    assert 0 < row["final_q_max_difference"] < 1e-6
    rc, data = run(validate_tier, tmp_path, *common, "--ise-rtol", 1e-2, "--tol-final", 1e-15)
    assert rc == 1 and not data["passes"] and data["passing_rtols"] == []
    assert "DOES NOT REPRODUCE ACCURATE's statistics at its fixed step" in capsys.readouterr().out


def test_validate_tier_bad_controller_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out.json"
    with pytest.raises(SystemExit) as e:
        validate_tier.main(["--controllers", "sfftac,pid", "--out", str(out)])
    assert e.value.code == 2 and "--controllers" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit) as e:  # a fixed-step tier has no tolerance to check
        validate_tier.main(["--tier", "fast", "--rtols", "1e-7", "--out", str(out)])
    assert e.value.code == 2 and "--rtols: the fast tier has a fixed step" in capsys.readouterr().err
    assert not out.exists()
    for module, tier in ((validate_tier, "--tier"), (throughput, "--solver")):  # nor a step-size controller
        with pytest.raises(SystemExit) as e:
            module.main([tier, "fast", "--pi", "--out", str(out)])
        assert e.value.code == 2 and "--pi: the fast tier has a fixed step" in capsys.readouterr().err
        assert not out.exists()


def test_gradient_cost(tmp_path):
    # Every mode but the tuner's (the next test) in one run, so that they share its compiles. Reverse mode and
    # forward mode differentiate the same steps, so their gradients agree to round-off; CVODES forward sensitivities
    # of the same mean ISE agree with forward mode. 0.3 s: over the first ~0.1 s the torque is saturated and the
    # gradient is 0.
    rc, data = run(gradient_cost, tmp_path, "--horizons", 0.3, "--batch", 2,
                   "--modes", "forward,reverse,forward_mode,cvodes", "--varpi2", 0.03, "--repeats", 1)
    assert rc == 0
    rows = {r["mode"]: r for r in data["results"]}
    assert [r["mode"] for r in data["results"]] == ["forward", "reverse", "forward_mode", "cvodes"]
    fwd, rev = rows["forward"], rows["reverse"]
    assert fwd["ratio_to_forward"] == 1.0 and rev["ratio_to_forward"] == pytest.approx(rev["best_s"] / fwd["best_s"])
    assert rev["value"] == pytest.approx(fwd["value"], rel=1e-12)
    assert len(rev["grad"]) == len(gradient_cost.TUNED_KEYS) and rev["finite_fraction"] == 1.0
    assert rev["memory_bytes"]["peak"] > 0
    assert np.max(np.abs(rev["grad"])) > 0 and rev["grad_rel_diff_to_forward_mode"] < 1e-6
    assert rows["cvodes"]["value"] == pytest.approx(rows["forward_mode"]["value"], rel=1e-6)
    assert rows["cvodes"]["grad_rel_diff_to_forward_mode"] < 3e-3  # measured 1.1e-3 (CVODES at rtol 1e-8)
    assert rows["cvodes"]["x_cvodes"] == 1.0 and rows["forward_mode"]["x_cvodes"] > 0


def test_gradient_cost_tuner_modes(tmp_path):
    # The tuner's own value-and-gradient (forward mode) and the reverse-mode variant agree, on the tuner's default
    # loop and cost (1 kHz with sensor noise, the tail term; their memory, a second compile of each program:
    # test_per_device_memory). 0.2 s: over the first 0.05 s the torque is saturated and the gradient is 0.
    # One row: the reverse-mode program compiles once per device that has rows (~30 s each).
    rc, data = run(gradient_cost, tmp_path, "--horizons", 0.2, "--batch", 1, "--modes", "tuner", "--repeats", 1,
                   "--no-tuner-memory")
    assert rc == 0
    rows = {r["mode"]: r for r in data["results"]}
    assert set(rows) == {"tuner_forward", "tuner", "tuner_reverse"}
    assert rows["tuner"]["value"] == pytest.approx(rows["tuner_forward"]["value"], rel=1e-9)
    assert np.max(np.abs(rows["tuner"]["grad"])) > 0
    assert rows["tuner_reverse"]["value"] == pytest.approx(rows["tuner"]["value"], rel=1e-9)
    assert rows["tuner_reverse"]["grad_rel_diff_to_tuner"] < 1e-4
    assert all(r["memory_bytes"] == {} for r in rows.values())
    assert data["config"]["tuner_loop"] == "digital"


def test_per_device_memory():
    """The memory of the program one device runs: its share of the rows (5 rows on 2 devices: 3), mapped."""
    def fn(args, row):
        return {"y": jnp.outer(row, row).sum() * args}

    rows = np.arange(5 * 64, dtype=np.float64).reshape(5, 64)
    memory = gradient_cost.per_device_memory(fn, jnp.float64(2.0), rows)
    share = -(-5 // len(jax.devices()))
    assert memory["argument"] >= share * 64 * 8 and memory["peak"] >= memory["argument"] + memory["output"] > 0


def test_accuracy(tmp_path):
    rc, data = run(accuracy, tmp_path, "--configs", "tsit5:1e-6", "--reference", "tsit5:1e-9", "--hard", 0,
                   "--t1", 0.05, "--repeats", 1, "--tol-final", 1e-3)
    assert rc == 0
    assert {r["state"] for r in data["results"]} == {"case1", "case2"}
    (summary,) = data["summary"]
    assert summary["acceptable"] and summary["max_final_error"] <= 1e-3
    assert data["recommendation"]["fastest_per_rollout"] == "tsit5:1e-6"
    steps = [r["steps"] for r in data["results"]]
    assert summary["total_s"] == pytest.approx(sum(r["best_s"] for r in data["results"]))
    assert summary["lockstep_s"] == pytest.approx(max(steps) * 2 * summary["total_s"] / sum(steps))


def test_profile_step(tmp_path):
    # --step-sample 0: the 10 s step counts would compile two more solves (~25 s of the suite); the tiers' 10 s
    # solves are tested in test_reference_solution.py and test_rosenbrock.py. --no-stiff: the STIFF rows are the
    # same timed solve with another solver (~15 s of compiles).
    rc, data = run(profile_step, tmp_path, "--evals", 20, "--widths", "1,2", "--steps-t1", 0.05, "--repeats", 1,
                   "--step-sample", 0, "--no-stiff")
    assert rc == 0
    rows = {r["what"]: r for r in data["results"]}
    assert {"vector field, batch 1", "vector field, vmap width 2", "float64 exp, per element of 4096"} <= set(rows)
    assert all(r["us"] > 0 for r in rows.values())
    solves = [r for r in data["results"] if r["what"].startswith(("Tsit5 step", "STIFF"))]
    assert len(solves) == 4 and all(r["steps"] > 0 for r in solves)
    assert sum(data["vector_field_hlo"]["transcendental_ops"].values()) > 0
    assert data["step_counts"] is None


def test_tuner_reads_histories(tmp_path):
    work = tmp_path / "work"
    for method in ("adam", "cmaes", "random"):
        (work / method).mkdir(parents=True)
    (work / "adam" / "history.csv").write_text(
        "iteration,train_cost,heldout_cost,grad_norm,wall_s,rollouts\n"
        "0,1.0,2.0,0.1,1.0,10\n1,1.0,,0.1,2.0,20\n2,1.0,1.0,0.1,3.0,30\n")
    # The tuner's own best-so-far column counts the starting gains (2.5, better than its first iterate).
    (work / "cmaes" / "history.csv").write_text(
        "iteration,train_cost,heldout_cost,best_heldout_cost,grad_norm,rollouts,wall_s\n"
        "0,,3.0,2.5,,40,1.5\n1,0.9,1.5,1.5,,80,3.0\n")
    (work / "random" / "history.csv").write_text(
        "iteration,train_cost,heldout_cost,best_heldout_cost,grad_norm,rollouts,wall_s\n"
        "0,,3.0,3.0,,0,1.0\n1,2.0,2.0,2.0,,120,2.0\n2,1.8,1.2,1.2,,240,3.0\n")
    rc, data = run(tuner, tmp_path, "--work", work, "--no-run")
    assert rc == 0
    adam, cmaes, random_search = data["results"]
    assert (adam["best_held_out"], cmaes["best_held_out"], random_search["best_held_out"]) == (1.0, 1.5, 1.2)
    assert adam["curve"]["rollouts"] == [10.0, 30.0] and adam["curve"]["best_held_out"] == [2.0, 1.0]
    assert cmaes["curve"]["wall_s"] == [1.5, 3.0] and cmaes["curve"]["best_held_out"] == [2.5, 1.5]
    # the common target is the worst method's best (CMA-ES's 1.5)
    assert adam["rollouts_to_reach_common_best"] == 30 and cmaes["rollouts_to_reach_common_best"] == 80
    assert random_search["rollouts_to_reach_common_best"] == 240
    assert (work / "tuner.png").is_file()


TWO_JOINT_URDF = """<?xml version="1.0"?>
<robot name="two_joint">
  <link name="base"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="link1"/><origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="30" velocity="10"/></joint>
  <link name="link1"><inertial><origin xyz="0.5 0 0" rpy="0 0 0"/><mass value="1.0"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="j2" type="revolute"><parent link="link1"/><child link="link2"/><origin xyz="1 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="30" velocity="10"/></joint>
  <link name="link2"><inertial><origin xyz="0.5 0 0" rpy="0 0 0"/><mass value="1.0"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
</robot>
"""


def test_robots_benchmark(tmp_path):
    # A two-joint arm from a URDF takes every path PUMA 560 does (URDFArm, the adam.jax baseline rows) at a
    # fraction of PUMA's compile time (173 s to ~20 s); PUMA's own dynamics are tested in test_robots.py.
    urdf = tmp_path / "two_joint.urdf"
    urdf.write_text(TWO_JOINT_URDF)
    rc, data = run(robots, tmp_path, "--robots", urdf, "--batch", "2", "--rollouts", 0, "--repeats", 1)
    assert rc == 0
    parts = {r["part"] for r in data["results"]["vector_field"]}
    assert parts == {"vector field, sfftac", "vector field, nsftsmc", "vector field, sfftac, adam.jax",
                     "vector field, nsftsmc, adam.jax", "M(q)", "C qd + G", "M solve", "lambda_min(M)",
                     "M(q), adam.jax", "C qd + G, adam.jax"}
    assert all(r["us_per_state"] > 0 for r in data["results"]["vector_field"])
