"""The gain tuner: reparametrisation, gradients against finite differences of a converged solve,
the command end to end, resume, interrupt, and bad input.

Horizons are 1-2 s and batches 1-3 states so that the whole file runs in about a minute; the
runs share one compile of each function (same horizon, weights and batch shape).
"""

import json
import math
import shutil
import sys

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sfftac_jax.montecarlo as mc
from sfftac_jax import PAPER_CASES
from sfftac_jax.bounds import t_max
from sfftac_jax.closed_loop import paper_closed_loop
from sfftac_jax.gains import ADMISSIBLE, SFFTACGains, check_admissible, load_gains
from sfftac_jax.plant import paper_true_arm
from sfftac_jax.simulate import SolverConfig
from sfftac_jax.uncertainty import PLANT_FIELDS, PlantSpread, batch_of, plant_row, sample_plants
from tuning import compare, figures, gap, heldout, optimize_gains
from tuning.background import in_background
from tuning.objective import CostWeights, batch_gradient, robust_mean, rollout_cost
from tuning.params import ABOVE_ONE_THETA_MAX, THETA_MAX, TUNABLE, Reparam, parse_freeze
from tuning.report import HISTORY_COLUMNS

HORIZON = 1.0
# Small enough for a quick test, long enough that these states' gradients explode without the
# tuner's measures (varpi2 floor + rtol 1e-9): at varpi2 = 0.03 and rtol = 1e-8 the first two
# had |dJ/dtheta| = 1.7e28 and 1.2e22 over 1 s (measured; finite differences: 0.58).
HARD_STATES = np.array(
    [[-0.11770696, -2.72801467, 0.79532595, -0.05610045], [1.79190195, -1.99889523, 0.45649133, -0.85281861]]
)
FINE = SolverConfig(solver=diffrax.Tsit5(), rtol=1e-12, atol=1e-12, dt=1e-5, max_steps=2_000_000)

QUICK = ["--iters", "2", "--batch", "1", "--horizon", str(HORIZON), "--heldout", "2", "--heldout-t1", "1",
         "--eval-every", "1", "--checkpoint-every", "1", "--no-deployment", "--test", "0",
         "--rate", "continuous"]  # fmt: skip; the digital default and the test set: tests/test_digital_tuning.py
QUICK_GROUP = pytest.mark.xdist_group("tuner_quick")
"""The tests that run QUICK's programs share one worker: the module's quick_run fixture runs once, and its
compiles serve the others."""


# ---- reparametrisation ---------------------------------------------------------------------------

thetas = st.lists(st.floats(-2 * THETA_MAX, 2 * THETA_MAX), min_size=len(TUNABLE), max_size=len(TUNABLE))


@settings(max_examples=40, deadline=None)
@given(thetas, st.floats(1e-4, 1.0))
def test_every_theta_gives_admissible_gains(theta, floor):
    rp = Reparam(SFFTACGains(), varpi2_floor=floor)
    g = check_admissible(rp.to_gains(np.array(theta)))
    assert float(g.varpi2) >= floor * (1 - 1e-15)
    assert float(g.k1) >= 1.0 and float(g.lambda1) >= 1.0


def admissible_value(key, x):
    """A value in key's admissible range from x in (0.01, 0.99): over six decades above the bound,
    and exactly on a closed bound (k1 = lambda1 = 1) for x < 0.1."""
    lo, lo_in, hi, _ = ADMISSIBLE[key]
    if hi == 1.0:
        return x
    if lo_in and x < 0.1:
        return lo
    return lo + 10 ** (-3 + 6 * x)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.01, 0.99), min_size=len(TUNABLE), max_size=len(TUNABLE)))
def test_gains_round_trip(xs):
    values = {k: admissible_value(k, x) for k, x in zip(TUNABLE, xs, strict=True)}
    values["varpi2"] = max(values["varpi2"], 0.03)
    gains = check_admissible(SFFTACGains(**values))
    back = Reparam(gains).to_gains(Reparam(gains).from_gains(gains))
    for k in TUNABLE:
        assert float(getattr(back, k)) == pytest.approx(values[k], rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-THETA_MAX, THETA_MAX), min_size=len(TUNABLE), max_size=len(TUNABLE)))
def test_theta_round_trip(theta):
    theta = np.array(theta)
    rp = Reparam(SFFTACGains())
    back = rp.from_gains(rp.to_gains(theta))
    reflected = {"k1", "lambda1", "varpi2"}  # lo * exp(|theta|): the branch theta >= 0 comes back
    expect = np.array([abs(t) if k in reflected else t for k, t in zip(TUNABLE, theta, strict=True)])
    # sigmoid and 1 + exp lose digits far out; compare where float64 still resolves them
    ok = np.abs(theta) < 15
    ok[TUNABLE.index("gamma2")] &= theta[TUNABLE.index("gamma2")] < ABOVE_ONE_THETA_MAX  # gamma2's cap
    np.testing.assert_allclose(back[ok], expect[ok], rtol=1e-9, atol=1e-9)


def test_freeze_holds_keys_and_starts_on_the_paper_gains():
    free = parse_freeze("k1,lambda1")
    rp = Reparam(SFFTACGains(k2=3.0), free)
    assert "k1" not in rp.free and rp.size == len(TUNABLE) - 2
    g = rp.to_gains(np.full(rp.size, 0.7))
    assert float(g.k1) == 1.0 and float(g.lambda1) == 1.0 and float(g.k2) == pytest.approx(math.exp(0.7))
    start = rp.to_gains(rp.start())
    assert float(start.k2) == pytest.approx(3.0) and float(start.varpi2) == pytest.approx(0.03)  # floor
    with pytest.raises(ValueError, match="varpi1"):
        parse_freeze("varpi1")
    with pytest.raises(ValueError, match="nothing left"):
        parse_freeze(",".join(TUNABLE))


def test_robust_mean_drops_failed_and_exploded_states():
    cost = np.array([2.0, 4.0, 3.0, np.inf, 1.0])
    grad = np.array([[1.0, 0.0], [0.0, 2.0], [1e30, 0.0], [0.0, 0.0], [np.nan, 1.0]])
    ok = np.array([True, True, True, True, True])
    bg = robust_mean(cost, grad, ok)
    assert bg.n_dropped == 3 and bg.cost == 3.0
    np.testing.assert_array_equal(bg.grad, [0.5, 1.0])
    none = robust_mean(cost, grad, np.zeros(5, bool))
    assert none.n_dropped == 5 and none.cost == math.inf and not none.grad.any()



def test_vmapped_heldout_sets_of_other_sizes_run_one_program_and_keep_their_rows(monkeypatch):
    """A vmapped continuous evaluation (an n-joint arm's `robot_lanes`) pads its rows to whole lane groups on
    every device, so that a set of 3 and one of 4 rows reach the compiled program with the same shapes (one program);
    each real row's metrics match those of the rows one at a time, and the padding rows are dropped."""
    n_dev = len(jax.devices())
    assert heldout.lane_groups(3, 2) == heldout.lane_groups(4, 2) == 4
    assert heldout.lane_groups(1, 2) == 2 and heldout.lane_groups(5, 2) == (8 if n_dev >= 2 else 6)
    loop = paper_closed_loop()
    x0s = np.array(heldout.heldout_states(7, 4))
    x0s[:, :2] *= 0.2  # short rollouts: 0.5 s of ACCURATE
    plants = sample_plants(jax.random.PRNGKey(3), 4, PlantSpread(0.1), paper_true_arm())
    shapes, compiled = [], mc._compiled_map

    def recording(*key):  # the rows each evaluation's compiled program receives
        program = compiled(*key)

        def run(args, block):
            shapes.append(jax.tree.leaves(block)[0].shape[0])
            return program(args, block)

        return run

    monkeypatch.setattr(mc, "_compiled_map", recording)
    # 4 lanes: whole lane groups are more rows than the device count's padding alone (4 and 4 on two devices).
    three = heldout.evaluate(loop, jax.tree.map(lambda a: np.asarray(a)[:3], (x0s, plants)), 0.5, lanes=4)
    four = heldout.evaluate(loop, (x0s, plants), 0.5, lanes=4)
    alone = heldout.evaluate(loop, (x0s, plants), 0.5)  # one row at a time: no padding
    assert heldout.lane_groups(3, 4) == heldout.lane_groups(4, 4) == 4 * min(n_dev, 3)
    assert shapes == [heldout.lane_groups(3, 4), heldout.lane_groups(4, 4), 4]
    assert three["ise"].shape == (3,) and four["ise"].shape == (4,)
    np.testing.assert_allclose(three["ise"], alone["ise"][:3], rtol=1e-7)
    np.testing.assert_allclose(four["ise"], alone["ise"], rtol=1e-7)
    np.testing.assert_array_equal(four["settle_time"], alone["settle_time"])

# ---- the gradient the tuner uses against finite differences of a converged solve -------------------


def test_tuner_gradient_matches_fine_finite_differences():
    """On two hard states and paper case 1, each on a perturbed true plant (robust tuning), at an
    interior point (off the reflection's kink, where central differences see |theta|), the tuner's
    robust-mean forward-mode gradient of the default cost matches central differences of the same
    cost evaluated with Tsit5 at rtol = atol = 1e-12, along random directions and along k2 and lambda3."""
    start = SFFTACGains(k1=1.3, lambda1=1.2, varpi2=0.05, k3=1.0)
    rp = Reparam(start)
    theta = rp.start()
    panel = np.vstack([HARD_STATES, [PAPER_CASES[1]]])
    plants = sample_plants(jax.random.PRNGKey(3), len(panel), PlantSpread(0.2, (0.0, 0.5)))
    weights = CostWeights()
    loop = paper_closed_loop("sfftac", rp.base)
    bg = batch_gradient(theta, rp, (panel, plants), HORIZON, weights, loop)
    assert bg.n_dropped == 0

    def cost(th, i):
        return rollout_cost(rp.apply(th, loop), panel[i], plant_row(plants, i), HORIZON, weights, FINE)[0]

    fine_cost = jax.jit(lambda th: jnp.mean(jnp.stack([cost(th, i) for i in range(len(panel))])))
    rng = np.random.default_rng(0)
    directions = [d / np.linalg.norm(d) for d in rng.normal(size=(2, rp.size))]
    directions += [np.eye(rp.size)[TUNABLE.index(k)] for k in ("k2", "lambda3")]
    h = 1e-4
    # The sensitivities converge only to first order where the saturation clip switches inside a
    # step: measured |error| <= 8e-4 per state (0.2 % of ||grad||), the same at rtol 1e-11. A
    # gradient of the discretisation (RK4 at dt = 1e-3: 30 % off) or an exploded one fails this.
    tol = 5e-3 * np.linalg.norm(bg.grad)
    for d in directions:
        fd = (float(fine_cost(theta + h * d)) - float(fine_cost(theta - h * d))) / (2 * h)
        assert float(bg.grad @ d) == pytest.approx(fd, abs=tol)
    assert float(fine_cost(theta)) == pytest.approx(bg.cost, rel=1e-6)


# ---- the command ---------------------------------------------------------------------------------


def strict_json(path):
    def reject(token):
        raise AssertionError(f"{path}: {token} in JSON")

    with open(path) as f:
        return json.load(f, parse_constant=reject)


def assert_no_nan(folder):
    for name in ("gains.json", "report.json", "history.csv"):
        text = (folder / name).read_text()
        assert "nan" not in text.lower() and "infinity" not in text.lower(), name


ISE_STAR = {"nominal": np.array([0.5, 0.25]), "uncertain": np.array([0.2, 0.4])}


@pytest.fixture(scope="module")
def bound_file(tmp_path_factory):
    """A bound.npz holding the quick run's held-out rows (2 states; nominal plant and held-out plants),
    with made-up ISE*, among unrelated rows and in another order: the tuner must find its rows by
    state and plant."""
    x0s = heldout.heldout_states(1000, 2)
    sets = {"nominal": batch_of(paper_true_arm(), 2),
            "uncertain": sample_plants(jax.random.PRNGKey(2000), 2, PlantSpread(0.2, (0.0, 0.5))),
            "unrelated": sample_plants(jax.random.PRNGKey(9), 2, PlantSpread(0.2, (0.0, 0.5)))}
    stars = {**ISE_STAR, "unrelated": np.array([9.0, 9.0])}
    rows = [(name, i) for name in ("unrelated", "uncertain", "nominal") for i in (1, 0)]
    data = {"x0": np.array([x0s[i] for _, i in rows]), "ise_star": np.array([stars[n][i] for n, i in rows]),
            "converged": np.ones(len(rows), bool)}
    for f in PLANT_FIELDS:
        data[f"plant_{f}"] = np.array([float(np.asarray(getattr(sets[n], f))[i]) for n, i in rows])
    data.update(t1=np.float64(QUICK[QUICK.index("--heldout-t1") + 1]), u_max=np.float64(30.0), disturbance="slow")
    path = tmp_path_factory.mktemp("bound") / "bound.npz"
    np.savez(path, **data)
    return path


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, bound_file):
    out = tmp_path_factory.mktemp("tuned")
    # The shipped 10 s bounds hold the same rows (held-out seeds 1000, 2000) but at another horizon than
    # --heldout-t1 1: they must be passed over (with a note) for the fixture's bound of the right horizon.
    shipped = [arg for p in gap.DEFAULT_BOUND_FILES for arg in ("--bound", str(p))]
    assert optimize_gains.main(QUICK + shipped + ["--bound", str(bound_file), "--out", str(out)]) == 0
    return out


@QUICK_GROUP
def test_quick_run_writes_every_output(quick_run):
    out = quick_run
    for name in ("gains.json", "history.csv", "report.json", "checkpoint.npz", *figures.FILENAMES):
        assert (out / name).is_file(), name
    for name in figures.FILENAMES:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    gains = load_gains(out / "gains.json")  # the loader `simulate --gains` uses
    check_admissible(gains)
    strict_json(out / "gains.json")
    report = strict_json(out / "report.json")
    for part in ("before", "after", "nsftsmc"):
        for plants in ("nominal", "uncertain"):  # the default run is robust: both held-out sets
            for key in ("mean_ise", "settle_time_p50", "settle_time_p95", "steady_state_error", "peak_abs_u",
                        "n_not_settled"):  # fmt: skip
                assert key in report[part][plants]
    assert max(report["after"]["nominal"]["peak_abs_u"]) <= 30.0
    assert set(report["targets"]) == {
        "t_max_within_paper",
        "nominal_mean_ise_ratio",
        "nominal_steady_state_error_lower",
        "nominal_peak_abs_u_within_u_max",
        "nominal_settle_time_p95_no_worse_than_nsftsmc",
        "uncertain_mean_ise_ratio",
        "uncertain_steady_state_error_lower",
        "uncertain_peak_abs_u_within_u_max",
        "uncertain_all_settled",
        "uncertain_settle_time_p95_at_most_4.5s",
    }
    # report.json's "after" is the best held-out point, and gains.json holds its gains and their certificate
    written = strict_json(out / "gains.json")
    certificate = written.pop("certificate")
    assert report["after"]["gains"] == written
    assert certificate["T_max"] == pytest.approx(t_max(gains, 0.5), rel=1e-12)
    assert report["after"]["bounds"] == certificate
    # the default certificate is the start's own T_max: no iterate weakens it
    bound = report["certificate"]["max_t_max"]
    assert bound == pytest.approx(t_max(SFFTACGains(), 0.5))
    assert np.all(compare.load_history(out)["t_max"] <= bound)
    # the optimality gap: each held-out row matched with its ISE* by state and plant
    assert (out / "tuning_gap.png").is_file()
    assert report["optimality_gap_notes"] == []  # the fixture's bound serves both sets
    for name in ("nominal", "uncertain"):
        g = report["optimality_gap"][name]
        assert g["n"] == g["n_bound_converged"] == 2
        for part in ("before", "after", "nsftsmc"):
            ise = np.array([r[f"{part}_ise"] for r in g["rows"]])
            assert np.mean(ise) == pytest.approx(report[part][name]["mean_ise"], rel=1e-12)
            np.testing.assert_allclose([r[f"{part}_ratio"] for r in g["rows"]], ise / ISE_STAR[name], rtol=1e-12)
            assert g["mean_ratio"][part] == pytest.approx(np.mean(ise / ISE_STAR[name]), rel=1e-12)
    history = compare.load_history(out)
    assert history["iteration"].tolist() == [0, 1, 2]
    assert history["rollouts"].tolist() == [0, 3, 6]  # batch 1 + the 2 paper cases per iteration
    assert np.all(np.isfinite(history["heldout_cost"]))  # --eval-every 1
    assert report["after"]["heldout_cost"] == pytest.approx(np.min(history["best_heldout_cost"]))
    assert_no_nan(out)


@QUICK_GROUP
def test_resume_continues_exactly(quick_run, tmp_path):
    resumed = tmp_path / "resumed"
    shutil.copytree(quick_run, resumed)
    args3 = ["--iters", "3"] + QUICK[2:]
    assert optimize_gains.main(args3 + ["--resume", str(resumed)]) == 0
    fresh = tmp_path / "fresh"
    assert optimize_gains.main(args3 + ["--out", str(fresh)]) == 0
    a, b = compare.load_history(resumed), compare.load_history(fresh)
    for col in HISTORY_COLUMNS:
        if col != "wall_s":
            np.testing.assert_array_equal(a[col], b[col], err_msg=col)
    assert strict_json(resumed / "gains.json") == strict_json(fresh / "gains.json")
    ra, rb = strict_json(resumed / "report.json"), strict_json(fresh / "report.json")
    assert ra["after"] == rb["after"] and ra["targets"] == rb["targets"]


def interrupt_at(monkeypatch, iteration: int):
    """Make the tuner's batch of `iteration` raise KeyboardInterrupt (as Ctrl-C there); returns the real function."""
    real_batch = optimize_gains.training_batch

    def interrupting(seed, k, *rest):
        if k == iteration:
            raise KeyboardInterrupt
        return real_batch(seed, k, *rest)

    monkeypatch.setattr(optimize_gains, "training_batch", interrupting)
    return real_batch


@QUICK_GROUP
def test_interrupt_leaves_best_gains_and_a_resumable_checkpoint(tmp_path, monkeypatch):
    out = tmp_path / "interrupted"
    real_batch = interrupt_at(monkeypatch, 2)
    assert optimize_gains.main(QUICK + ["--out", str(out)]) == 130
    check_admissible(load_gains(out / "gains.json"))
    assert compare.load_history(out)["iteration"].tolist() == [0, 1]
    assert not (out / "report.json").exists()
    monkeypatch.setattr(optimize_gains, "training_batch", real_batch)
    assert optimize_gains.main(QUICK + ["--resume", str(out)]) == 0
    assert compare.load_history(out)["iteration"].tolist() == [0, 1, 2]
    assert_no_nan(out)


@QUICK_GROUP
def test_the_first_step_in_the_background_equals_the_main_threads(quick_run, tmp_path, monkeypatch):
    # The first training step runs in a background thread (tuning.background). Interrupted there, a run keeps its
    # iteration-0 checkpoint; resumed, it computes that step in the main thread: the history and the gains must be
    # the uninterrupted run's, bit for bit.
    out = tmp_path / "first"
    real_batch = interrupt_at(monkeypatch, 1)
    assert optimize_gains.main(QUICK + ["--out", str(out)]) == 130
    assert compare.load_history(out)["iteration"].tolist() == [0]
    monkeypatch.setattr(optimize_gains, "training_batch", real_batch)
    assert optimize_gains.main(QUICK + ["--resume", str(out)]) == 0
    a, b = compare.load_history(out), compare.load_history(quick_run)
    for col in HISTORY_COLUMNS:
        if col != "wall_s":
            np.testing.assert_array_equal(a[col], b[col], err_msg=col)
    assert strict_json(out / "gains.json") == strict_json(quick_run / "gains.json")


def test_background_work_returns_its_value_or_raises_its_error():
    assert in_background(lambda: 6 * 7).result(timeout=60) == 42
    with pytest.raises(ZeroDivisionError):
        in_background(lambda: 1 / 0).result(timeout=60)


@QUICK_GROUP
def test_cmaes_runs_on_the_same_objective(tmp_path):
    pytest.importorskip("cma")
    out = tmp_path / "cmaes"
    assert optimize_gains.main(["--iters", "1"] + QUICK[2:] + ["--method", "cmaes", "--out", str(out)]) == 0
    history = compare.load_history(out)
    popsize = 4 + int(3 * math.log(len(TUNABLE)))  # cma's default
    assert history["rollouts"].tolist() == [0, (popsize + 1) * 3]  # candidates + the mean, 3 states each
    assert np.isnan(history["grad_norm"]).all()  # empty fields: no gradient
    assert np.all(history["t_max"] <= t_max(SFFTACGains(), 0.5))
    check_admissible(load_gains(out / "gains.json"))
    assert_no_nan(out)


@QUICK_GROUP
def test_random_search_keeps_the_certificate(tmp_path):
    out = tmp_path / "random"
    args = ["--iters", "1"] + QUICK[2:] + ["--method", "random", "--sigma0", "1.0", "--out", str(out)]
    assert optimize_gains.main(args) == 0
    history = compare.load_history(out)
    assert history["rollouts"].tolist() == [0, 13 * 3]  # 12 candidates + the iterate, 3 states each
    # the start sits on T_max = 17.57 s, so about half the candidates land outside: each is restored first
    assert np.all(history["t_max"] <= t_max(SFFTACGains(), 0.5))
    report = strict_json(out / "report.json")
    assert report["after"]["bounds"]["T_max"] <= t_max(SFFTACGains(), 0.5)
    assert_no_nan(out)


@QUICK_GROUP
def test_compare_reads_both_histories(quick_run, tmp_path):
    assert compare.main(["--run", f"a={quick_run}", "--run", f"b={quick_run}", "--out", str(tmp_path)]) == 0
    summary = strict_json(tmp_path / "compare.json")
    assert summary["a"]["total_rollouts"] == 6 and summary["a"] == summary["b"]
    assert summary["a"]["iteration"] == [0, 1, 2]


# ---- bad input: exit 2, one line, nothing written ---------------------------------------------------


def snapshot(folder):
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.iterdir()}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--init", "{bad}"], "not valid JSON"),
        (["--init", '{"gamma1": 1.5}'], "'gamma1' = 1.5 is outside its admissible range (0, 1)"),
        (["--init", '{"k9": 1}'], "unknown key"),
        (["--freeze", "k1,bogus"], "unknown key(s) bogus"),
        (["--horizon", "0.005"], "--horizon"),
        (["--init", '{"gamma2": 1.05}', "--max-t-max", "17.57"], "already exceeds --max-t-max 17.57 s"),
        (["--max-t-max", "10"], "the starting gains' T_max = 17.57 s (zeta = 0.5) already exceeds"),
        (["--bound", "{not an npz}"], "is not a readable .npz archive"),
        (["--rate", "continuous", "--continuous-fraction", "0.5"], "with --rate continuous every row is continuous"),
        (["--rate", "continuous", "--tv-cap", "1.2"], "--rate continuous has none"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, extra, message):
    out = tmp_path / "out"
    out.mkdir()
    (out / "gains.json").write_text("{}\n")
    before = snapshot(out)
    if extra[0] in ("--init", "--bound"):
        path = tmp_path / "file"
        path.write_text(extra[1])
        extra = [extra[0], str(path), *extra[2:]]
    assert optimize_gains.main(extra + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert snapshot(out) == before


@pytest.mark.parametrize("flag", ["--iters", "--batch"])
def test_zero_iterations_or_batch_is_a_usage_error(tmp_path, capsys, flag):
    with pytest.raises(SystemExit) as e:
        optimize_gains.main([flag, "0", "--out", str(tmp_path / "out")])
    assert e.value.code == 2 and "must be an integer >= 1" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--max-t-max", "0"], "must be > 0 seconds"),
        (["--max-t-max", "-3"], "must be > 0 seconds"),
        (["--plant-spread", "1"], "must lie in [0, 1), got 1"),
        (["--plant-spread", "-0.1"], "must lie in [0, 1)"),
        (["--payload", "0.5:0.1"], "the range is reversed"),
        (["--payload=-1:0"], "cannot be negative"),
        (["--payload", "0.5"], "expected LO:HI"),
        (["--payload", "a:b"], "must be numbers"),
        (["--continuous-fraction", "1"], "must lie in [0, 1), got 1"),
        (["--continuous-fraction", "-0.5"], "--continuous-fraction"),
        (["--tv-cap", "0"], "--tv-cap"),
        (["--w-tv-cap", "nan"], "--w-tv-cap"),
        (["--test", "-1"], "--test"),
        (["--test-seed", "-1"], "--test-seed"),
        (["--test-noise-seed", str(2**32)], "--test-noise-seed"),
    ],
)
def test_bad_certificate_and_plant_flags_are_usage_errors(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as e:
        optimize_gains.main(extra + ["--out", str(tmp_path / "out")])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_resume_of_a_folder_that_is_not_a_checkpoint(tmp_path, capsys):
    (tmp_path / "checkpoint.npz").write_bytes(b"not an npz")
    before = snapshot(tmp_path)
    assert optimize_gains.main(["--resume", str(tmp_path)]) == 2
    assert "cannot be read" in capsys.readouterr().err
    assert optimize_gains.main(["--resume", str(tmp_path / "missing")]) == 2
    assert "not a tuning checkpoint" in capsys.readouterr().err
    assert snapshot(tmp_path) == before


@QUICK_GROUP
def test_resume_of_another_configuration(quick_run, capsys):
    before = snapshot(quick_run)
    assert optimize_gains.main(QUICK[:2] + ["--batch", "4"] + QUICK[4:] + ["--resume", str(quick_run)]) == 2
    err = capsys.readouterr().err
    assert "belongs to another configuration" in err and "batch: checkpoint 1, now 4" in err
    assert snapshot(quick_run) == before


def test_cmaes_without_cma_says_how_to_install(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "cma", None)  # import cma -> ImportError
    assert optimize_gains.main(["--method", "cmaes", "--out", str(tmp_path / "out")]) == 2
    assert "pip install -e .[bench]" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_help_runs():
    with pytest.raises(SystemExit) as e:
        optimize_gains.main(["--help"])
    assert e.value.code == 0
