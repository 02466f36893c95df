"""The tuner's checkpoint as data (issue 19, items 1, 4 and 5): no code from a checkpoint, exact resume
of every method through the file, one line and exit 2 on a damaged or hostile checkpoint, on a bad
seed, bound file or horizon; a bound file of other settings is not used for the optimality gap.

Nothing here solves an ODE: the methods run on a cheap stand-in cost, and the command is stopped by
its input checks, so the file takes a few seconds.
"""

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest

from sfftac_jax.closed_loop import paper_closed_loop
from sfftac_jax.gains import SFFTACGains, gains_to_dict
from tuning import checkpoint, evaluation, gap, heldout, methods, optimize_gains, report
from tuning.certificate import Certificate
from tuning.objective import BatchGradient, CostWeights
from tuning.params import Reparam

BATCH = (np.zeros((3, 4)), None)  # the stand-in costs below read only the batch's length


def stand_in_costs(thetas, reparam, batch, t1, weights, robot="two-link"):
    """A smooth cost of each candidate, instead of rollouts: what resume must reproduce is the optimiser."""
    thetas = np.atleast_2d(thetas)
    return np.sum((thetas - 0.3) ** 2, axis=1) + 0.1 * np.sum(np.sin(3 * thetas), axis=1)


def stand_in_gradient(theta, reparam, batch, t1, weights, robot="two-link"):
    theta = np.asarray(theta, np.float64)
    cost = float(stand_in_costs(theta, reparam, batch, t1, weights)[0])
    return BatchGradient(cost, 2 * (theta - 0.3) + 0.3 * np.cos(3 * theta), 0, np.full(3, cost))


@pytest.fixture
def stand_in(monkeypatch):
    monkeypatch.setattr(methods, "candidate_costs", stand_in_costs)
    monkeypatch.setattr(methods, "batch_gradient", stand_in_gradient)


def make(name: str):
    # No certificate: the projections are not what is tested, and the inactive one costs nothing.
    return methods.make_method(name, 0.15, 0.3, Certificate(math.inf))


def point(n_sets: int = 2) -> dict:
    """An evaluation of a gains point with the types the tuner stores (floats, lists, arrays, int keys)."""
    names = ("nominal", "uncertain")[:n_sets]
    stats = {"heldout_cost": 1.25, "mean_ise": 0.1 + 1e-17, "settle_time_p50": 2.5, "settle_time_p95": math.inf,
             "n_not_settled": 1, "steady_state_error": np.float64(1 / 3), "peak_abs_u": [30.0, 12.5], "n_failed": 0,
             "n": 2}  # fmt: skip
    return {"cost": 1.0 / 7.0, "stats": {k: dict(stats) for k in names},
            "settle": {k: np.array([1.5, np.inf]) for k in names}, "ise": {k: np.array([0.5, 1 / 3]) for k in names},
            "traces": {1: np.linspace(0.0, 1.0, 11), 2: np.linspace(1.0, 0.0, 11)}}


def full_state(method_name: str = "adam", config: dict | None = None) -> dict:
    rp = Reparam(SFFTACGains())
    theta = rp.start()
    row = dict.fromkeys(report.HISTORY_COLUMNS, None)
    return {
        "config": {"robot": "two-link", "seed": 0, "method": method_name} if config is None else config,
        "iteration": 1,
        "theta": theta + 0.1,
        "opt_state": make(method_name).init(theta, 0),
        "before": point(),
        "best": {"iteration": 1, "gains": gains_to_dict(SFFTACGains()), **point()},
        "history": [dict(row, iteration=0, wall_s=0.5), dict(row, iteration=1, train_cost=math.inf, wall_s=1.5)],
        "rollouts": 3,
        "wall_s": 1.5,
    }


def assert_same(a, b, where="state"):
    """Equal values and types, arrays bit for bit with their dtype (NaN equal to NaN)."""
    assert type(a) is type(b), (where, type(a), type(b))
    if isinstance(a, dict):
        assert list(a) == list(b), where
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b), where
    else:
        assert a == b, where


# ---- the file ------------------------------------------------------------------------------------


def test_round_trip_is_exact_and_data_only(tmp_path):
    state = full_state()
    checkpoint.save(tmp_path, state)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.npz"]
    with np.load(tmp_path / "checkpoint.npz", allow_pickle=False) as z:  # every member loads without pickle
        doc = json.loads(z["state_json"].tobytes().decode())
        assert all(z[k].dtype != object for k in z.files)
        assert {"theta", "opt_state/[1][0].mu", "opt_state/[1][0].count", "best/traces/2"} <= set(z.files)
    assert doc["format"] == checkpoint.FORMAT and doc["version"] == checkpoint.VERSION
    loaded = checkpoint.load(tmp_path, state["config"], make("adam"), state["theta"] - 0.1,
                             report.HISTORY_COLUMNS)
    expect = dict(state, before=dict(state["before"]), best=dict(state["best"]))
    for p in (expect["before"], expect["best"]):  # np.float64 comes back as the float it is
        p["stats"] = {k: dict(v, steady_state_error=float(v["steady_state_error"])) for k, v in p["stats"].items()}
    assert_same(expect, loaded)


@pytest.mark.parametrize(
    "opt_state, message",
    [({"es": object()}, "opt_state/es is a object"), ({"w": CostWeights()}, "opt_state/w is a CostWeights"),
     ({"a": np.array(["x"], dtype=object)}, "opt_state/a is an array of object")],
)
def test_a_state_that_is_not_data_is_not_written(tmp_path, opt_state, message):
    with pytest.raises(TypeError, match=message):
        checkpoint.save(tmp_path, dict(full_state(), opt_state=opt_state))
    assert not (tmp_path / "checkpoint.npz").exists()


@pytest.mark.parametrize("key", checkpoint.STATE_KEYS)
def test_a_checkpoint_missing_a_key_is_refused_in_one_line(tmp_path, key):
    state = full_state()
    checkpoint.save(tmp_path, {k: v for k, v in state.items() if k != key})
    with pytest.raises(checkpoint.CheckpointError, match=f"not a complete checkpoint: the state has no {key}") as e:
        checkpoint.load(tmp_path, state["config"])
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s: s["best"].pop("gains"), "best has no gains"),
        (lambda s: s["before"]["ise"].pop("uncertain"), "before/ise covers the sets ['nominal']"),
        (lambda s: s["history"].pop(), "history has 1 rows for iteration 1"),
        (lambda s: s["history"][1].pop("t_max"), "history row 1 has no t_max"),
        (lambda s: s.update(iteration=True), "iteration is a bool"),
        (lambda s: s.update(theta=[0.0]), "theta is a list"),
        (lambda s: s["opt_state"].pop("[1][0].nu"), "the optimiser state does not fit --method: expected the keys"),
        (lambda s: s["opt_state"].update({"[1][0].mu": np.zeros(3)}), "Adam's [1][0].mu is not a float64 array"),
        (lambda s: s.update(theta=np.zeros(4)), "theta has shape (4,)"),
    ],
)
def test_a_damaged_checkpoint_is_refused_in_one_line(tmp_path, change, message):
    state = full_state()
    change(state)
    checkpoint.save(tmp_path, state)
    with pytest.raises(checkpoint.CheckpointError) as e:
        checkpoint.load(tmp_path, state["config"], make("adam"), Reparam(SFFTACGains()).start(),
                        report.HISTORY_COLUMNS)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_a_checkpoint_of_another_configuration_is_refused(tmp_path):
    state = full_state()
    checkpoint.save(tmp_path, state)
    with pytest.raises(checkpoint.CheckpointError, match="robot: checkpoint 'two-link', now 'puma560'"):
        checkpoint.load(tmp_path, dict(state["config"], robot="puma560"))
    # a tuple in the configuration equals the list that JSON gives back
    checkpoint.save(tmp_path, dict(state, config={"payload": [0.0, 0.5]}))
    assert checkpoint.load(tmp_path, {"payload": (0.0, 0.5)})["config"] == {"payload": [0.0, 0.5]}


# ---- hostile files: nothing runs, one line, exit 2 --------------------------------------------------


class Hostile:
    """Unpickling it creates `marker`: what a pickle that runs code would do."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def refused(capsys, folder: Path) -> str:
    assert optimize_gains.main(["--resume", str(folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("name", ["checkpoint.pkl", "checkpoint.npz"])
def test_a_hostile_pickle_runs_nothing(tmp_path, capsys, name):
    marker = tmp_path / "marker"
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / name).write_bytes(pickle.dumps(Hostile(marker)))
    err = refused(capsys, folder)
    assert ("is a checkpoint of an older tuner" if name.endswith("pkl") else "cannot be read") in err
    assert not marker.exists()
    assert sorted(p.name for p in folder.iterdir()) == [name]


def test_a_hostile_npz_with_an_object_array_runs_nothing(tmp_path, capsys):
    marker = tmp_path / "marker"
    folder = tmp_path / "run"
    folder.mkdir()
    text = json.dumps({"format": checkpoint.FORMAT, "version": checkpoint.VERSION, "state": {}})
    # np.savez pickles the object array into the archive; loading it with allow_pickle would run it
    np.savez(folder / "checkpoint.npz", state_json=np.frombuffer(text.encode(), np.uint8),
             theta=np.array([Hostile(marker)], dtype=object))
    err = refused(capsys, folder)
    assert "cannot be read" in err and "allow_pickle=False" in err
    assert not marker.exists()


def test_a_checkpoint_without_config_is_refused_by_the_command(tmp_path, capsys):
    state = full_state()
    del state["config"]
    checkpoint.save(tmp_path, state)
    assert "not a complete checkpoint: the state has no config" in refused(capsys, tmp_path)


def test_the_pickle_of_version_1_is_not_read(tmp_path, capsys):
    (tmp_path / "checkpoint.pkl").write_bytes(pickle.dumps({"format": "sfftac-jax tuning checkpoint v1"}))
    err = refused(capsys, tmp_path)
    assert "checkpoint.pkl is a checkpoint of an older tuner" in err and "not read" in err


# ---- exact resume of every method through the file -------------------------------------------------


@pytest.mark.parametrize("name", methods.METHODS)
def test_resume_through_the_file_equals_an_uninterrupted_run(tmp_path, stand_in, name):
    if name == "cmaes":
        pytest.importorskip("cma")
    method, rp, w = make(name), Reparam(SFFTACGains()), CostWeights()
    theta0 = rp.start()

    def run(theta, opt_state, steps):
        costs = []
        for _ in range(steps):
            r = method.step(theta, opt_state, rp, BATCH, 1.0, w, paper_closed_loop("sfftac", rp.base))
            theta, opt_state = r.theta, r.opt_state
            costs.append(r.train_cost)
        return theta, opt_state, costs

    np.random.seed(123)
    outer = np.random.get_state()
    theta_a, state_a, costs_a = run(theta0, method.init(theta0, 7), 5)
    if name == "cmaes":  # cma draws from NumPy's global generator; the caller's is left alone
        assert_same(list(np.random.get_state()[1:]), list(outer[1:]))
    theta_b, state_b, costs_b = run(theta0, method.init(theta0, 7), 2)
    ck = dict(full_state(name), theta=theta_b, opt_state=state_b)
    checkpoint.save(tmp_path, ck)
    loaded = checkpoint.load(tmp_path, ck["config"], method, theta0)
    theta_c, state_c, costs_c = run(loaded["theta"], loaded["opt_state"], 3)
    assert costs_b + costs_c == costs_a
    np.testing.assert_array_equal(theta_c, theta_a)
    assert_same(state_a, state_c)
    assert costs_a[-1] < costs_a[0]  # it optimises at all


def test_cmaes_state_that_does_not_replay_is_refused(tmp_path, stand_in):
    pytest.importorskip("cma")
    method, rp = make("cmaes"), Reparam(SFFTACGains())
    loop = paper_closed_loop("sfftac", rp.base)
    r = method.step(rp.start(), method.init(rp.start(), 0), rp, BATCH, 1.0, CostWeights(), loop)
    bad = dict(r.opt_state, solutions=r.opt_state["solutions"] + 1e-9)
    checkpoint.save(tmp_path, dict(full_state("cmaes"), opt_state=bad))
    with pytest.raises(checkpoint.CheckpointError, match="CMA-ES generation 1 does not replay"):
        checkpoint.load(tmp_path, full_state("cmaes")["config"], method, rp.start())


def test_cmaes_seed_stays_in_cmas_range():
    pytest.importorskip("cma")
    rp = Reparam(SFFTACGains())
    for seed in (0, 2**32 - 2, 2**32 - 1):
        state = make("cmaes").init(rp.start(), seed)
        assert 1 <= state["seed"] < 2**32
        make("cmaes").check_state(state, rp.start())


# ---- the tuner's input checks: one line, exit 2, nothing written -----------------------------------


@pytest.mark.parametrize(
    "flag, value",
    [("--seed", "9223372036854775808"), ("--seed", "-1"), ("--heldout-seed", str(2**70)),
     ("--heldout-plant-seed", "-5")],
)
def test_a_seed_out_of_range_is_refused_before_anything_is_written(tmp_path, capsys, flag, value):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        optimize_gains.main([flag, value, "--out", str(out)])
    assert e.value.code == 2 and "must be an integer in [0, 2^32)" in capsys.readouterr().err
    assert not out.exists()


def one_line_error(capsys, argv, out: Path) -> str:
    assert optimize_gains.main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert not out.exists()
    return err


@pytest.mark.parametrize("flag", ["--horizon", "--heldout-t1"])
def test_a_horizon_past_the_limit_is_refused_with_the_limit(tmp_path, capsys, flag):
    err = one_line_error(capsys, [flag, "1e9"], tmp_path / "out")
    assert flag in err and "exceeds the longest horizon accepted, 1000 s" in err


def test_a_bound_that_is_an_npy_array_is_refused(tmp_path, capsys):
    np.save(tmp_path / "x.npy", np.zeros((2, 4)))
    err = one_line_error(capsys, ["--bound", str(tmp_path / "x.npy")], tmp_path / "out")
    assert "is not a readable .npz archive (a single .npy array" in err


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"x0": np.zeros(4)}, "x0 is a float64 array of shape (4,), not (N, 4)"),
        ({"ise_star": np.zeros(3)}, "ise_star is a float64 array of shape (3,), not (2,)"),
        ({"plant_m1": np.zeros((2, 2))}, "plant_m1 is a float64 array of shape (2, 2)"),
        ({"t1": np.zeros(2)}, "t1 is not one positive number"),
        ({"disturbance": np.str_("loud")}, "disturbance is not one of"),
    ],
)
def test_a_bound_npz_of_wrong_shapes_is_refused_up_front(tmp_path, capsys, fields, message):
    data = {"x0": np.zeros((2, 4)), "ise_star": np.ones(2), "converged": np.ones(2, bool), **fields}
    np.savez(tmp_path / "bound.npz", **data)
    err = one_line_error(capsys, ["--bound", str(tmp_path / "bound.npz")], tmp_path / "out")
    assert message in err


# ---- the optimality gap uses only a bound of the held-out rollouts' settings -------------------------


def gaps_at(t1: float, init: SFFTACGains | None = None):
    """optimality_gaps of the default held-out sets' first 2 rows (in the shipped bound files) at horizon t1."""
    import jax

    from sfftac_jax.uncertainty import PlantSpread, sample_plants

    x0s = heldout.heldout_states(1000, 2)
    plants = sample_plants(jax.random.PRNGKey(2000), 2, PlantSpread(0.2, (0.0, 0.5)))
    evaluate = evaluation.Evaluator(x0s, plants, t1, CostWeights())
    ise = {"ise": {"nominal": np.ones(2), "uncertain": np.ones(2)}}
    state = {"config": {"init": gains_to_dict(init or SFFTACGains())}, "before": ise, "best": ise}
    bounds = [gap.load_bound(p) for p in gap.DEFAULT_BOUND_FILES]
    return evaluation.optimality_gaps(evaluate, bounds, state, ise)


def test_shipped_10s_bounds_give_no_gap_at_another_horizon():
    gaps, notes = gaps_at(10.0)
    assert all(g is not None for g in gaps.values()) and notes == []
    gaps, notes = gaps_at(1.0)
    assert gaps == {"nominal": None, "uncertain": None}
    assert len(notes) == 2 and all("is over t1 = 10 s, the held-out rollouts over 1 s" in n for n in notes)
    gaps, notes = gaps_at(10.0, SFFTACGains(u_max=20.0))
    assert gaps == {"nominal": None, "uncertain": None} and "u_max = 30 N m" in notes[0]


def test_bound_rows_match_to_the_last_bits_not_beyond():
    """A held-out row is a bound's row within gap.MATCH_RTOL: another jaxlib's rounding of the seeded draw (a few
    ULP) keeps the shipped bound; a state 1e-9 away, or a row the bound does not hold, gets no gap."""
    import jax

    from sfftac_jax.uncertainty import PlantSpread, sample_plants

    bound = gap.load_bound(gap.DEFAULT_BOUND_FILES[1])
    x0s = heldout.heldout_states(1000, 3)
    plants = sample_plants(jax.random.PRNGKey(2000), 3, PlantSpread(0.2, (0.0, 0.5)))
    exact = gap.matching_rows(bound, x0s, plants)
    assert exact is not None
    np.testing.assert_array_equal(bound["x0"][exact], x0s)
    ulps = np.nextafter(np.nextafter(x0s, np.inf), np.inf)
    plants_ulp = jax.tree.map(lambda a: np.nextafter(np.asarray(a), -np.inf), plants)
    np.testing.assert_array_equal(gap.matching_rows(bound, ulps, plants_ulp), exact)
    assert gap.matching_rows(bound, x0s + np.array([0.0, 1e-9, 0.0, 0.0]), plants) is None
    assert gap.matching_rows(bound, x0s[::-1], plants) is None  # the states of one row with the plant of another
    np.testing.assert_array_equal(gap.matching_rows(bound, x0s[::-1], jax.tree.map(lambda a: a[::-1], plants)),
                                  exact[::-1])


def test_bound_settings_are_read_and_compared():
    shipped = gap.load_bound(gap.DEFAULT_BOUND_FILES[0])
    assert (shipped["t1"], shipped["u_max"], shipped["disturbance"]) == (10.0, 30.0, "slow")
    assert gap.settings_mismatch(shipped, 10.0, 30.0) is None
    assert gap.settings_mismatch(dict(shipped, disturbance="full"), 10.0, 30.0) is None
    assert "disturbance 'none'" in gap.settings_mismatch(dict(shipped, disturbance="none"), 10.0, 30.0)
    old = {k: v for k, v in shipped.items() if k not in ("u_max", "disturbance")}
    assert "records no u_max, disturbance" in gap.settings_mismatch(old, 10.0, 30.0)
