"""Monte-Carlo: batched = a loop of single rollouts, sharded = unsharded, statistics = NumPy/SciPy, CLI I/O."""

import dataclasses
import json
import math

import jax
import numpy as np
import pytest
from scipy import stats

from sfftac_jax import ACCURATE
from sfftac_jax.batch import rollout_metrics
from sfftac_jax.cli import main
from sfftac_jax.closed_loop import paper_closed_loop
from sfftac_jax.montecarlo import (
    average_ranks,
    batch_statistics,
    default_lanes,
    error_envelope,
    initial_error_norm,
    log_slope,
    median_by_bins,
    pearson,
    percentile_inf,
    rollout_mesh,
    run_rollouts,
    spearman,
)
from sfftac_jax.plant import paper_true_arm
from sfftac_jax.reference import PaperReference

T1 = 0.5
TOL = 1.0  # a band that some of these states enter within T1, so that settling times are compared
# An easy, a medium and a hard state (4.5k..115k steps over 10 s) and a paper case.
X0S = np.array(
    [
        [1.0, 0.5, 0.0, 0.0],
        [2.95, -1.16, -0.84, 0.85],
        [-0.27, -3.08, -0.17, -0.86],
        [1.32, 1.55, 0.41, 0.65],
        [-1.4, -2.39, 0.26, 0.83],
    ]
)


@pytest.fixture(scope="module")
def sharded():
    """SFFTAC over X0S on both test devices, chunks of 2 (3 chunks, the last one padded)."""
    assert len(jax.devices()) == 2
    return run_rollouts(paper_closed_loop("sfftac"), X0S, T1, chunk=2, tol=TOL, progress=False)


def assert_metrics_close(a: dict, b: dict):
    # Different compilations of the same rollout differ in the last bits, which the adaptive
    # solver amplifies up to its own accuracy: measured 1.5e-5 rad in z1(T1) of the hard state
    # (X0S[2]), whose stiff boundary layer ACCURATE resolves to ~2e-5 rad. Rows of different
    # states differ by > 0.1, so a mixed-up or padded row still fails.
    np.testing.assert_array_equal(a["success"], b["success"])
    assert np.isfinite(a["settle_time"]).sum() >= 2
    np.testing.assert_allclose(a["settle_time"], b["settle_time"], atol=1e-12)
    for key in ("ise", "final_error", "max_abs_u", "err", "steady_state_error", "t_reached"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=1e-5, err_msg=key)


@pytest.mark.xdist_group("montecarlo_sharded")  # one worker builds the fixture
def test_batched_equals_a_loop_of_single_rollouts(sharded):
    loop = paper_closed_loop("sfftac")
    one = jax.jit(lambda x0: rollout_metrics(loop, x0, T1, tol=TOL))
    singles = [jax.device_get(one(x0)) for x0 in X0S]
    looped = {k: np.stack([s[k] for s in singles]) for k in singles[0]}
    assert sharded.metrics["err"].shape == (len(X0S), int(round(T1 / 0.01)) + 1)
    assert_metrics_close(sharded.metrics, looped)
    assert sharded.chunk == 2 and sharded.n_padded == 1 and sharded.lanes == 1
    assert sharded.devices == ["cpu:0", "cpu:1"]


@pytest.mark.xdist_group("montecarlo_sharded")  # one worker builds the fixture
def test_sharded_equals_unsharded_and_vmapped_lanes(sharded):
    loop = paper_closed_loop("sfftac")
    single_device = run_rollouts(loop, X0S, T1, chunk=4, tol=TOL, devices=jax.devices()[:1], progress=False)
    assert single_device.devices == ["cpu:0"]
    assert_metrics_close(sharded.metrics, single_device.metrics)
    # The map engine (diffrax's own loop), every rollout of a device vmapped together, gives the same numbers.
    vmapped = run_rollouts(loop, X0S, T1, chunk=6, lanes=3, tol=TOL, engine="map", progress=False)
    assert vmapped.lanes == 3 and vmapped.chunk == 6 and vmapped.engine == "map"
    assert_metrics_close(sharded.metrics, vmapped.metrics)


def test_queue_refills_its_lanes_like_the_map_engine():
    # 5 states in one chunk of 6 over 2 devices: 3 rows per device through 2 lanes, so a lane is refilled
    # (and one device's third row is the padding copy). The reference is diffrax's own loop, one at a time.
    loop = paper_closed_loop("sfftac")
    queue = run_rollouts(loop, X0S, T1, chunk=6, lanes=2, tol=TOL, progress=False)
    mapped = run_rollouts(loop, X0S, T1, chunk=6, tol=TOL, engine="map", progress=False)
    assert (queue.engine, queue.lanes, queue.n_padded) == ("queue", 2, 1) and mapped.lanes == 1
    assert_metrics_close(queue.metrics, mapped.metrics)


def test_failed_rollouts_fail_alike_in_both_engines():
    # 3000 solver steps: the easy states reach t = 1 s, the hard ones stop part-way (max_steps).
    loop = paper_closed_loop("sfftac")
    solver = dataclasses.replace(ACCURATE, max_steps=3000)
    runs = [run_rollouts(loop, X0S, 1.0, solver=solver, chunk=6, lanes=2, engine=e, progress=False)
            for e in ("queue", "map")]
    queue, mapped = (r.metrics for r in runs)
    assert 0 < queue["success"].sum() < len(X0S)
    np.testing.assert_array_equal(queue["success"], mapped["success"])
    np.testing.assert_array_equal(queue["t_reached"], mapped["t_reached"])
    failed = ~mapped["success"]
    assert np.all(mapped["t_reached"][failed] < 1.0)
    for key in ("settle_time", "ise", "final_error", "max_abs_u"):
        assert not np.isfinite(queue[key][failed]).any() and not np.isfinite(mapped[key][failed]).any(), key
    np.testing.assert_allclose(queue["final_error"][~failed], mapped["final_error"][~failed], rtol=1e-4, atol=1e-5)


def test_default_lanes_on_cpu_keep_four_rollouts_per_lane_up_to_64():
    mesh = rollout_mesh()
    assert [default_lanes(mesh, b) for b in (1, 3, 4, 32, 128, 256, 512)] == [1, 1, 1, 8, 32, 64, 64]
    assert default_lanes(mesh, 512, engine="map") == 1


def test_an_unknown_engine_is_an_error():
    with pytest.raises(ValueError, match="unknown engine 'vmap'"):
        run_rollouts(paper_closed_loop("nsftsmc"), X0S, 0.1, engine="vmap", progress=False)


def test_an_empty_batch_is_an_error():
    with pytest.raises(ValueError, match="N >= 1"):
        run_rollouts(paper_closed_loop("nsftsmc"), np.zeros((0, 4)), 0.1, progress=False)


# ---- statistics against NumPy / SciPy ---------------------------------------------------------------


def test_percentile_inf_is_numpys_on_finite_data_and_inf_beyond_the_settled():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 10, 37)
    for q in (0, 5, 50, 95, 99.5, 100):
        assert percentile_inf(x, q) == pytest.approx(np.percentile(x, q), rel=1e-14)
    x[:4] = np.inf  # 4 of 37 never settled: p50 is finite, p95 (position 34.2 of 0..36) is not
    finite = np.sort(x)[:33]
    assert percentile_inf(x, 50) == finite[18]  # position 36 * 0.5
    assert percentile_inf(x, 89) == math.inf  # position 32.04: the upper neighbour is the first inf
    assert percentile_inf(x, 95) == math.inf
    assert percentile_inf(x, 100) == math.inf
    assert percentile_inf(x, 88) == pytest.approx(finite[31] + 0.68 * (finite[32] - finite[31]), rel=1e-12)
    with pytest.raises(ValueError):
        percentile_inf(np.array([1.0, np.nan]), 50)


def test_error_envelope_matches_per_time_percentiles_over_finite_rows():
    rng = np.random.default_rng(2)
    err = rng.lognormal(size=(40, 7))
    err[3, 5] = np.nan  # a failed rollout
    err[8, 2] = np.inf
    env = error_envelope(err)
    kept = np.delete(err, [3, 8], axis=0)
    assert env.shape == (4, 7)
    for j in range(7):
        col = np.sort(kept[:, j])
        np.testing.assert_allclose(env[:, j], [np.percentile(col, q) for q in (5, 50, 95)] + [col[-1]], rtol=1e-14)
    assert np.isnan(error_envelope(np.full((2, 3), np.nan))).all()


def test_ranks_and_correlations_match_scipy():
    rng = np.random.default_rng(3)
    x = rng.uniform(0.1, 6, 300)
    y = np.round(3 + 0.2 * np.log(x) + rng.normal(0, 0.1, 300), 2)  # on a 0.01 grid: many ties
    np.testing.assert_allclose(average_ranks(y), stats.rankdata(y), rtol=0, atol=0)
    assert spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic, rel=1e-12)
    assert pearson(x, y) == pytest.approx(stats.pearsonr(x, y).statistic, rel=1e-12)
    assert log_slope(x, y) == pytest.approx(stats.linregress(np.log(x), y).slope, rel=1e-12)
    assert math.isnan(pearson(np.ones(5), y[:5])) and math.isnan(log_slope(np.ones(5), y[:5]))


def test_median_by_bins_and_batch_statistics():
    rng = np.random.default_rng(4)
    n = 23
    norm = rng.uniform(0.1, 6, n)
    settle = 3 + norm / 3
    settle[np.argmax(norm)] = np.inf
    bins = median_by_bins(norm, settle, n_bins=5)
    order = np.argsort(norm)
    assert [b["n"] for b in bins] == [5, 5, 5, 4, 4]
    assert bins[0]["settle_time_p50"] == pytest.approx(np.median(settle[order[:5]]))
    assert bins[-1]["z1_0_norm_max"] == norm.max()
    assert bins[-1]["settle_time_p50"] == pytest.approx(np.median(settle[order[-4:]]))  # 1 inf of 4: finite

    x0s = rng.uniform(-1, 1, (n, 4))
    success = np.ones(n, bool)
    success[7] = False
    metrics = {
        "settle_time": settle,
        "ise": rng.uniform(0, 5, n),
        "final_error": rng.normal(0, 1e-3, (n, 2)),
        "max_abs_u": np.where(np.arange(n)[:, None] < 6, 30.0, 12.0) * np.ones((n, 2)),
        "success": success,
        "t_reached": np.where(success, 10.0, 4.2),
    }
    s = batch_statistics(metrics, x0s, norm, u_max=30.0)
    ok = np.isfinite(settle)
    assert s["fraction_settled"] == pytest.approx((n - 1) / n) and s["n_settled"] == n - 1
    assert s["settle_time_max"] == math.inf and s["settle_time_max_settled"] == settle[ok].max()
    assert s["settle_time_p50"] == pytest.approx(np.median(settle))
    assert s["spearman_settle_vs_z1_0_norm"] == pytest.approx(1.0)
    assert s["pearson_settle_vs_z1_0_norm"] == pytest.approx(1.0)
    assert s["fraction_saturated"] == pytest.approx(6 / n)
    assert s["failed"]["count"] == 1
    assert s["failed"]["rollouts"] == [{"index": 7, "x0": list(x0s[7]), "t_reached": 4.2}]


def test_initial_error_norm():
    q_d0 = np.asarray(PaperReference()(0.0)[0])
    np.testing.assert_allclose(q_d0, [1.25 - 1.4 + 0.35, 1.25 + 1 - 0.25])
    norm = initial_error_norm(X0S, q_d0)
    np.testing.assert_allclose(norm, [math.hypot(r[0] - 0.2, r[1] - 2.0) for r in X0S])


# ---- the command --------------------------------------------------------------------------------------


def test_ics_round_trip_into_x0_and_the_outputs(tmp_path):
    ics = tmp_path / "ics.npy"
    np.save(ics, X0S[:3])
    out = tmp_path / "out"
    rc = main(["montecarlo", "--ics", str(ics), "--controller", "nsftsmc", "--t1", "0.3", "--no-progress",
               "--out", str(out)])
    assert rc == 0
    data = np.load(out / "montecarlo.npz")
    np.testing.assert_array_equal(data["x0"], X0S[:3])
    assert data["nsftsmc_settle_time"].shape == (3,)
    assert data["nsftsmc_final_error"].shape == (3, 2) and data["nsftsmc_max_abs_u"].shape == (3, 2)
    assert data["nsftsmc_err_envelope"].shape == (4, 31)
    assert "sfftac_settle_time" not in data
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 3 and summary["controllers"] == ["nsftsmc"]
    assert summary["initial_states"]["source"] == "file"
    assert summary["nsftsmc"]["failed"]["count"] == 0
    assert summary["bounds"]["T_max"] == pytest.approx(2 * (4.5 + 30 / 7))
    assert summary["execution"]["n_devices"] == 2
    assert summary["execution"]["chunk"] == 4  # 3 states: the default 256 shrinks to a multiple of 2 devices
    for name in ("settle_vs_z1.png", "settle_hist.png", "err_envelope.png"):
        assert (out / name).stat().st_size > 1000


def test_plant_spread_writes_each_rollouts_plant(tmp_path):
    ics = tmp_path / "ics.npy"
    np.save(ics, X0S[:3])
    out = tmp_path / "out"
    rc = main(["montecarlo", "--ics", str(ics), "--controller", "sfftac", "--t1", "0.2", "--no-progress",
               "--plant-spread", "0.2", "--payload", "0:0.5", "--out", str(out)])
    assert rc == 0
    data = np.load(out / "montecarlo.npz")
    for f in ("m1", "J1", "J2"):
        ratio = data[f"plant_{f}"] / getattr(paper_true_arm(), f)
        assert ratio.shape == (3,) and np.all((ratio >= 0.8) & (ratio <= 1.2)) and np.ptp(ratio) > 0
    assert np.all((data["plant_m2"] >= 0.4) & (data["plant_m2"] <= 1.1))
    np.testing.assert_array_equal(data["plant_l1"], 1.0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plants"]["plant_spread"] == 0.2 and summary["plants"]["payload"] == [0.0, 0.5]
    # the rollouts ran on those plants: a loop of single rollouts on each gives the same ISE
    for i in range(3):
        values = {f: float(data[f"plant_{f}"][i]) for f in ("m1", "m2", "J1", "J2")}
        plant = dataclasses.replace(paper_true_arm(), **values)
        one = rollout_metrics(paper_closed_loop("sfftac").with_plant(plant), X0S[i], 0.2)
        assert data["sfftac_ise"][i] == pytest.approx(float(one["ise"]), rel=1e-6)


def bad_ics(tmp_path, array):
    path = tmp_path / "bad.npy"
    np.save(path, array)
    return ["--ics", str(path)]


@pytest.mark.parametrize(
    "make_args, message",
    [
        (lambda p: ["--ics", str(p / "missing.npy")], "does not exist"),
        (lambda p: bad_ics(p, np.zeros((3, 3))), "expected (N, 4)"),
        (lambda p: bad_ics(p, np.zeros(4)), "expected (N, 4)"),
        (lambda p: bad_ics(p, np.zeros((0, 4))), "is empty"),
        (lambda p: bad_ics(p, np.array([[0.0, 1.0, np.nan, 0.0]])), "NaN or inf"),
        (lambda p: bad_ics(p, np.array([[0.0, 0, 0, 0], [0.0, np.inf, 0, 0]])), "NaN or inf"),
        (lambda p: bad_ics(p, np.array([["a", "b", "c", "d"]])), "real numbers"),
        (lambda p: ["--q-range", "1", "-1"], "--q-range: the low end 1 exceeds the high end -1"),
        (lambda p: ["--qd-range", "0.5", "0.2"], "--qd-range"),
        (lambda p: ["--t1", "0.005"], "--t1"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, make_args, message):
    out = tmp_path / "out"
    rc = main(["montecarlo", *make_args(tmp_path), "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("args", [["--n", "0"], ["--n", "-3"], ["--zeta", "1"], ["--n", "4", "--ics", "x.npy"],
                                  ["--plant-spread", "1"], ["--plant-spread", "-0.5"], ["--payload", "0.5:0.1"],
                                  ["--payload=-1:0"], ["--payload", "x"]])
def test_bad_flags_are_argparse_errors(tmp_path, args):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["montecarlo", *args, "--out", str(out)])
    assert e.value.code == 2
    assert not out.exists()


@pytest.mark.parametrize("flags, controller, tier", [
    ([], "sfftac", "stiff"),  # validated (benchmarks.validate_tier) and 4x faster: the default
    ([], "nsftsmc", "accurate"),  # validated, but slower than Tsit5
    ([], "ct-pid", "accurate"),  # never validated
    (["--no-saturation"], "sfftac", "accurate"),
    (["--no-disturbance"], "sfftac", "accurate"),
    (["--plant-spread", "0.2"], "sfftac", "accurate"),
    (["--t1", "20"], "sfftac", "accurate"),
    (["--tol", "0.001"], "sfftac", "accurate"),
    (["--robot", "puma560"], "sfftac", "accurate"),
    (["--gains", "tuning/tuned_gains.json"], "sfftac", "accurate"),  # only the paper gains were validated
    (["--gains", "tuning/tuned_gains.json", "--solver", "stiff"], "sfftac", "stiff"),
    (["--solver", "accurate"], "sfftac", "accurate"),
    (["--solver", "fast"], "nsftsmc", "fast"),
])  # fmt: skip
def test_auto_picks_the_stiff_tier_only_where_it_was_validated(flags, controller, tier):
    from sfftac_jax.cli import build_parser
    from sfftac_jax.commands.montecarlo import solver_for
    from sfftac_jax.robots import get_robot
    from sfftac_jax.uncertainty import PlantSpread

    args = build_parser().parse_args(["montecarlo", *flags, "--out", "unused"])
    assert solver_for(args, get_robot(args.robot), controller, PlantSpread(args.plant_spread, args.payload)) == tier


def test_compile_options_fall_back_only_where_the_jaxlib_lacks_them():
    """montecarlo._compile_with: an option this jaxlib does not know means a plain compile; any other error raises."""
    from sfftac_jax.montecarlo import _compile_with

    class Lowered:
        def __init__(self, error):
            self.error, self.calls = error, []

        def compile(self, compiler_options=None):
            self.calls.append(compiler_options)
            if compiler_options and self.error:
                raise RuntimeError(self.error)
            return "compiled"

    unknown = Lowered("INVALID_ARGUMENT: No such compile option: 'xla_cpu_use_fusion_emitters'")
    assert _compile_with(unknown, {"xla_cpu_use_fusion_emitters": False}) == "compiled"
    assert unknown.calls == [{"xla_cpu_use_fusion_emitters": False}, None]
    known = Lowered(None)
    assert _compile_with(known, {"xla_cpu_use_fusion_emitters": False}) == "compiled" and len(known.calls) == 1
    with pytest.raises(RuntimeError, match="out of memory"):
        _compile_with(Lowered("RESOURCE_EXHAUSTED: out of memory"), {"xla_cpu_use_fusion_emitters": False})


def test_run_rollouts_compiles_with_the_cpu_options_and_recompiles_without_them(monkeypatch):
    """A continuous Monte-Carlo on CPUs compiles with montecarlo.CPU_COMPILER_OPTIONS; with the options set to {}
    (XLA's defaults) the same call compiles again, plainly, and gives the same rollouts to round-off."""
    from sfftac_jax import FAST
    from sfftac_jax import montecarlo as mc

    seen, compile_with = [], mc._compile_with

    def recording(lowered, options):
        seen.append(options)
        return compile_with(lowered, options)

    monkeypatch.setattr(mc, "_compile_with", recording)
    monkeypatch.setattr(mc, "_COMPILED", {})  # no program another test of this worker compiled
    loop, x0s = paper_closed_loop("sfftac"), X0S[:2]
    a = run_rollouts(loop, x0s, 0.05, solver=FAST, progress=False)
    monkeypatch.setattr(mc, "CPU_COMPILER_OPTIONS", {})
    b = run_rollouts(loop, x0s, 0.05, solver=FAST, progress=False)
    assert len(seen) == 2 and seen[0] == {"xla_cpu_use_fusion_emitters": False} and not seen[1]  # a plain compile
    np.testing.assert_allclose(a.metrics["ise"], b.metrics["ise"], rtol=1e-9)  # RK4: a fixed grid, no step control


def test_map_states_compiles_with_the_options_it_is_given(monkeypatch):
    """map_states passes compiler_options to XLA (one program per option set), and a jaxlib that does not know
    an option gets the plain program: the same numbers either way."""
    from typing import NamedTuple

    from sfftac_jax import montecarlo as mc

    class Double(NamedTuple):
        def __call__(self, args, row):
            return {"y": args * row}

    seen, shard = [], mc.shard_over_states

    def recording(per_device, mesh, compiler_options=None):
        seen.append(compiler_options)
        return shard(per_device, mesh, compiler_options)

    monkeypatch.setattr(mc, "shard_over_states", recording)
    rows, two = np.arange(6.0).reshape(3, 2), np.asarray(2.0)
    plain = mc.map_states(Double(), two, rows)
    older = mc.map_states(Double(), two, rows, compiler_options=mc.CPU_COMPILER_OPTIONS)
    unknown = mc.map_states(Double(), two, rows, compiler_options={"xla_no_such_option_here": 1})
    assert seen == [None, {"xla_cpu_use_fusion_emitters": False}, {"xla_no_such_option_here": 1}]
    for out in (plain, older, unknown):
        np.testing.assert_array_equal(out["y"], 2.0 * rows)


def test_the_tuner_gradient_takes_the_older_emitters_on_the_digital_loop_of_arms_without_a_closed_form():
    from sfftac_jax import montecarlo as mc
    from sfftac_jax.digital import DigitalLoop
    from tuning.objective import CostWeights, gradient_compiler_options

    continuous = CostWeights()
    digital = continuous._replace(digital=DigitalLoop(rate=1000))
    two_link = paper_closed_loop("sfftac")

    class Library(type(two_link.plant)):  # the same arm, declared as library code (as a URDF arm is)
        closed_form = False

    library = dataclasses.replace(two_link, plant=Library(**{f.name: getattr(two_link.plant, f.name)
                                                             for f in dataclasses.fields(two_link.plant)}))
    assert gradient_compiler_options(library, digital) == mc.CPU_COMPILER_OPTIONS
    for loop, weights in ((two_link, digital), (two_link, continuous), (library, continuous)):
        assert gradient_compiler_options(loop, weights) == {}
