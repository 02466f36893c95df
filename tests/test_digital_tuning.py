"""The tuner on the digital loop: the tail term, the digital held-out sets, the deployment check and the
worst-plant search (tuning/objective.py, tuning/deployment.py)."""

import json
import math

import jax
import numpy as np
import pytest

from sfftac_jax.digital import DigitalLoop
from tuning import deployment, optimize_gains
from tuning.objective import continuous_rows, robust_mean, tail_mean


def test_tail_mean_is_the_mean_of_the_worst_fraction():
    values = np.array([1.0, 9.0, 3.0, 7.0, 5.0, 2.0, 8.0, 4.0])
    cvar, worst = tail_mean(values, 0.25)
    assert cvar == pytest.approx((9.0 + 8.0) / 2) and sorted(worst.tolist()) == [1, 6]
    assert tail_mean(values, 1.0)[0] == pytest.approx(values.mean())
    assert tail_mean(values, 0.01)[0] == 9.0  # at least one row


def test_robust_mean_adds_the_tail_and_its_gradient():
    cost = np.array([1.0, 4.0, 2.0, 3.0])
    grad = np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0], [0.0, 3.0]])
    bg = robust_mean(cost, grad, np.ones(4, bool), tail=0.5, tail_level=0.5)
    assert bg.cost == pytest.approx(2.5 + 0.5 * 3.5)
    np.testing.assert_allclose(bg.grad, grad.mean(axis=0) + 0.5 * grad[[1, 3]].mean(axis=0))


DIGITAL = ["--iters", "1", "--batch", "1", "--horizon", "0.3", "--heldout", "2", "--heldout-t1", "0.5",
           "--eval-every", "1", "--rate", "500", "--noise-q", "1e-3", "--noise-qd", "0.1", "--w-tv", "0.01",
           "--w-tail", "0.5", "--adversary", "1",
           "--test", "2", "--test-seed", "1000", "--test-plant-seed", "2000", "--test-noise-seed", "3000"]  # fmt: skip
# The test set drawn with the held-out set's seeds is the held-out set: its fresh scores must equal the report's.


def assert_close(got, want, rel=1e-9):
    """Equal JSON trees, numbers to `rel` (inf and None exactly)."""
    if isinstance(want, dict):
        assert set(got) == set(want)
        for k in want:
            assert_close(got[k], want[k], rel)
    elif isinstance(want, list):
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert_close(g, w, rel)
    elif isinstance(want, float) and math.isfinite(want):
        assert got == pytest.approx(want, rel=rel, abs=1e-300)
    else:
        assert got == want


def test_a_digital_run_reports_its_sets_the_deployment_and_the_worst_plant(tmp_path, monkeypatch):
    # The deployment conditions cut to the one the run trains on: its held-out rollouts are compiled already.
    train = DigitalLoop(rate=500, noise_q=1e-3, noise_qd=0.1)
    monkeypatch.setattr(deployment, "CONDITIONS", {"1khz_noise_1e-3": train})
    # That condition takes the held-out digital sets' statistics: they must equal fresh rollouts.
    evaluate_conditions, reused = deployment.evaluate_conditions, []

    def checked(loop, sets, t1, weights, seed, u_max=30.0, known=None):
        got = evaluate_conditions(loop, sets, t1, weights, seed, u_max, known)
        fresh = evaluate_conditions(loop, sets, t1, weights, seed, u_max)
        assert json.dumps(got, sort_keys=True) == json.dumps(fresh, sort_keys=True)
        reused.append(set(known or ()))
        return got

    monkeypatch.setattr(deployment, "evaluate_conditions", checked)
    out = tmp_path / "tuned"
    assert optimize_gains.main([*DIGITAL, "--out", str(out)]) == 0
    assert reused == [{"nominal", "uncertain"}] * 3  # before, after, NSFTSMC
    report = json.loads((out / "report.json").read_text())
    assert report["config"]["digital"]["rate_hz"] == 500 and report["config"]["w_tail"] == 0.5
    for part in ("before", "after", "nsftsmc"):
        assert set(report[part]) >= {"nominal", "uncertain", "digital_nominal", "digital_uncertain"}
        assert report[part]["digital_uncertain"]["torque_variation_mean"] > 0
        worst = report[part]["digital_uncertain"]["worst_row"]
        assert 0 <= worst["index"] < 2 and math.isfinite(worst["cost"])
    dep = report["deployment"]
    assert set(dep["conditions"]) == {"1khz_noise_1e-3"} and dep["conditions"]["1khz_noise_1e-3"]["rate_hz"] == 500
    for cond in dep["conditions"]:
        for plants in ("nominal", "uncertain"):
            assert dep["after"][cond][plants]["n"] == 2
    assert "1khz_noise_1e-3_uncertain_torque_variation_ratio" in dep["targets"]
    assert all(isinstance(t["met"], bool) for t in dep["targets"].values())
    test = report["test"]  # every target scored again by tuning.evaluation.score_targets
    assert set(test["targets"]) == set(report["targets"]) | set(dep["targets"]) and test["of"] == len(test["targets"])
    assert test["met"] == sum(t["met"] for t in test["targets"].values())
    # (the nominal held-out set also rolls out the paper cases: another vmap width, so equal to round-off)
    for label in ("before", "after", "nsftsmc"):
        for name in ("nominal", "uncertain"):
            assert_close(test["statistics"][label]["continuous"][name], report[label][name])
    for label in ("before", "after"):
        assert_close(test["statistics"][label]["1khz_noise_1e-3"], dep[label]["1khz_noise_1e-3"])
    assert {k: v["met"] for k, v in test["targets"].items()} == {**{k: v["met"] for k, v in report["targets"].items()},
                                                                 **{k: v["met"] for k, v in dep["targets"].items()}}
    (case,) = report["worst_plants"]["cases"]
    assert case["worst_cost"] >= case["centre_cost"]  # the search keeps the worst point it saw
    assert all(0.8 - 1e-12 <= f <= 1.2 + 1e-12 for f in case["worst_factors"])
    assert 0.0 <= case["worst_payload"] <= 0.5
    assert set(case["after"]) == {"settle_time", "ise", "success"}


def test_continuous_rows_are_spread_evenly():
    assert continuous_rows(14, 0.5).tolist() == [False, True] * 7
    assert np.flatnonzero(continuous_rows(8, 0.25)).tolist() == [3, 7]
    assert not continuous_rows(5, 0.0).any()
    assert [c.sum() for c in map(lambda f: continuous_rows(14, f), (0.1, 0.3, 0.75))] == [1, 4, 10]  # floor(f b)


def test_a_mixed_batch_costs_each_row_on_its_own_loop():
    """--continuous-fraction: the mixed batch's rows and gradients equal those of each loop's batch alone."""
    from sfftac_jax.closed_loop import paper_closed_loop
    from sfftac_jax.gains import SFFTACGains
    from sfftac_jax.uncertainty import batch_of
    from tuning.objective import CostWeights, batch_gradient
    from tuning.params import Reparam

    rp, loop = Reparam(SFFTACGains()), paper_closed_loop()
    x0s = np.array([[0.4, 1.2, 0.0, 0.0], [0.1, 1.6, 0.5, -0.5]])
    batch = (x0s, batch_of(loop.plant, 2), np.array([0.0, 1.0]))
    digital = CostWeights(tv=0.01, digital=DigitalLoop(rate=500, noise_q=1e-3, noise_qd=0.1))
    theta, t1 = rp.start(), 0.2
    mixed = batch_gradient(theta, rp, batch, t1, digital._replace(continuous_fraction=0.5), loop)
    alone = [batch_gradient(theta, rp, jax.tree.map(lambda a, i=i: np.asarray(a)[i:i + 1], batch), t1, w, loop)
             for i, w in enumerate((digital, digital._replace(digital=None)))]
    np.testing.assert_allclose(mixed.per_state_cost, [a.cost for a in alone], rtol=1e-12)
    np.testing.assert_allclose(mixed.grad, np.mean([a.grad for a in alone], axis=0), rtol=1e-10)
    assert alone[0].cost != pytest.approx(alone[1].cost, rel=1e-6)  # the two loops differ on these rows


def test_a_digital_batch_vmapped_per_device_equals_one_row_at_a_time():
    """The digital rows of a batch share one vmap per device (part_lanes): the costs and gradients equal those of
    the rows mapped one at a time, and the candidates' costs those of the gradient's batch."""
    from sfftac_jax.closed_loop import paper_closed_loop
    from sfftac_jax.gains import SFFTACGains
    from sfftac_jax.montecarlo import map_states, split_loop
    from sfftac_jax.uncertainty import batch_of
    from tuning.objective import CostWeights, StateGradient, batch_gradient, candidate_costs, part_lanes
    from tuning.params import Reparam

    rp, loop = Reparam(SFFTACGains()), paper_closed_loop()
    x0s = np.array([[0.4, 1.2, 0.0, 0.0], [0.1, 1.6, 0.5, -0.5], [-1.0, 0.3, 0.2, 0.1], [2.0, -0.5, -0.3, 0.4],
                    [0.7, 0.7, 0.0, 1.0]])
    batch = (x0s, batch_of(loop.plant, 5), np.arange(5.0))
    w = CostWeights(tv=0.01, tail=0.5, digital=DigitalLoop(rate=500, noise_q=1e-3, noise_qd=0.1))
    theta, t1 = rp.start(), 0.2
    assert part_lanes(w, 5) == -(-5 // len(jax.devices())) > 1 and part_lanes(w._replace(digital=None), 5) is None
    vmapped = batch_gradient(theta, rp, batch, t1, w, loop)
    dynamic, static = split_loop(loop)
    one = map_states(StateGradient(t1, w, static=static), (np.asarray(theta), rp, dynamic), batch, lanes=None)
    alone = robust_mean(one["cost"], one["grad"], one["success"], w.tail, w.tail_level)
    np.testing.assert_allclose(vmapped.per_state_cost, alone.per_state_cost, rtol=1e-12)
    np.testing.assert_allclose(vmapped.grad, alone.grad, rtol=1e-10)
    assert vmapped.cost == pytest.approx(alone.cost, rel=1e-12)
    assert candidate_costs(theta[None], rp, batch, t1, w, loop)[0] == pytest.approx(alone.cost, rel=1e-12)


def test_robust_mean_adds_the_torque_variation_hinge_on_the_digital_rows():
    from tuning.objective import CostWeights, tv_cap_penalty

    w = CostWeights(digital=DigitalLoop(rate=500), tv_cap=2.0, w_tv_cap=3.0)
    assert tv_cap_penalty(1.9, w) == (0.0, 0.0)  # free below the cap
    assert tv_cap_penalty(3.0, w) == pytest.approx((3.0 * 0.5**2, 2 * 3.0 * 0.5 / 2.0))
    assert tv_cap_penalty(3.0, w._replace(digital=None)) == (0.0, 0.0)  # no digital loop, no cap
    cost, grad = np.array([1.0, 4.0, 2.0]), np.array([[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]])
    tv, tv_grad = np.array([2.0, 9.0, 4.0]), np.array([[1.0, 1.0], [5.0, 5.0], [0.0, 2.0]])
    digital = np.array([True, False, True])  # row 1 is continuous: its tv is not averaged
    bg = robust_mean(cost, grad, np.ones(3, bool), cap=(w, tv, tv_grad, digital))
    value, slope = tv_cap_penalty(3.0, w)  # mean tv over rows 0 and 2
    assert bg.cost == pytest.approx(cost.mean() + value)
    np.testing.assert_allclose(bg.grad, grad.mean(axis=0) + slope * tv_grad[[0, 2]].mean(axis=0))


def test_the_capped_batch_gradient_matches_central_differences_of_its_cost():
    """--tv-cap: the batch gradient with the hinge active (the tv gradient carried beside J's through the same
    forward-mode pass) against central differences of the candidates' cost of the same rows and noise."""
    from sfftac_jax.closed_loop import paper_closed_loop
    from sfftac_jax.gains import SFFTACGains
    from sfftac_jax.uncertainty import batch_of
    from tuning.objective import CostWeights, batch_gradient, candidate_costs
    from tuning.params import Reparam

    gains = SFFTACGains(varpi2=0.03)  # a smooth boundary layer, as test_digital's gradient check
    rp, loop = Reparam(gains), paper_closed_loop("sfftac", gains)
    x0s = np.array([[0.4, 1.2, 0.0, 0.0], [0.1, 1.6, 0.5, -0.5]])
    batch = (x0s, batch_of(loop.plant, 2), np.array([0.0, 1.0]))
    w = CostWeights(digital=DigitalLoop(rate=1000, noise_q=1e-4, noise_qd=1e-2))  # the mixed batch's mask:
    t1 = 0.2  # test_robust_mean_adds_the_torque_variation_hinge_on_the_digital_rows
    theta = rp.start() + 0.1  # off theta = 0, where k1 = lo exp(|theta|) has its kink (tuning/params.py)
    w = w._replace(tv_cap=1.0, w_tv_cap=1e-4)  # a cap far below the rows' tv (10-400 /s): the hinge is active
    bg = batch_gradient(theta, rp, batch, t1, w, loop)
    assert bg.cost > np.mean(bg.per_state_cost) + 1e-3
    rng = np.random.default_rng(0)
    directions = np.stack([bg.grad / np.linalg.norm(bg.grad), rng.standard_normal(theta.size)])
    h = 1e-5
    # One candidate batch (one compile): the point itself, then the four steps.
    costs = candidate_costs(np.concatenate([theta[None], theta + h * directions, theta - h * directions]), rp, batch,
                            t1, w, loop)
    assert costs[0] == pytest.approx(bg.cost, rel=1e-12)
    fd = (costs[1:3] - costs[3:]) / (2 * h)
    np.testing.assert_allclose(directions @ bg.grad, fd, rtol=1e-5)  # the hinge's gradient dominates J's here


def test_the_heldout_cost_adds_the_hinge_on_the_sets_mean_torque_variation():
    from tuning import heldout
    from tuning.objective import CostWeights, tv_cap_penalty

    t1 = 1.0
    err = np.abs(np.random.default_rng(0).standard_normal((3, 101))) * 0.1
    metrics = {"err": err, "ise": np.array([1.0, 2.0, 3.0]), "success": np.ones(3, bool),
               "max_abs_u": np.full((3, 2), 30.0), "torque_variation": np.array([600.0, 1200.0, 1800.0])}
    w = CostWeights(digital=DigitalLoop(rate=500))
    assert heldout.mean_tv(metrics, 30.0) == pytest.approx(1200.0 / 60.0)
    capped = w._replace(tv_cap=10.0, w_tv_cap=4.0)  # mean tv 20 /s: twice the cap
    plain = heldout.heldout_cost(metrics, w, t1)
    assert heldout.heldout_cost(metrics, capped, t1) == pytest.approx(plain + 4.0)
    assert tv_cap_penalty(20.0, capped)[0] == pytest.approx(4.0)
    assert heldout.heldout_cost(metrics, w._replace(tv_cap=25.0, w_tv_cap=4.0), t1) == pytest.approx(plain)


def test_heldout_sets_of_other_noise_seeds_share_one_program():
    """The noise seed of a held-out set is data: sets of other seeds (the test set's) reuse the compiled program,
    and each row still gets the noise of fold_in(PRNGKey(seed), row), as a lone rollout with that key."""
    from sfftac_jax import montecarlo as mc
    from sfftac_jax.closed_loop import paper_closed_loop
    from sfftac_jax.digital import digital_rollout_metrics, row_key
    from sfftac_jax.metrics import TOL
    from sfftac_jax.plant import paper_true_arm
    from sfftac_jax.uncertainty import batch_of
    from tuning import heldout

    loop, t1 = paper_closed_loop("sfftac"), 0.05
    x0s = np.array([[0.21, 2.01, 0.0, 0.0], [0.19, 1.98, 0.01, 0.0]])  # near q_d(0): the torque is not saturated
    batch = (x0s, batch_of(paper_true_arm(), 2))
    noisy = DigitalLoop(rate=1000, noise_q=1e-3, noise_qd=0.1)
    programs = mc._compiled_map.cache_info().currsize
    one, two, again = (heldout.evaluate(loop, batch, t1, noisy, noise_seed=s) for s in (11, 12, 11))
    assert mc._compiled_map.cache_info().currsize <= programs + 1  # one program (none if another test made it)
    np.testing.assert_array_equal(one["ise"], again["ise"])
    assert np.all(one["ise"] != two["ise"])
    for row, x0 in enumerate(x0s):
        lone = digital_rollout_metrics(loop, x0, t1, noisy, row_key(11, row), TOL)
        assert float(lone["ise"]) == pytest.approx(one["ise"][row], rel=1e-9)


def test_the_worst_plant_search_compiles_once_for_every_row(monkeypatch):
    """The row's noise id is traced: the search's gradient program serves every searched state (with
    eqx.filter_jit a Python float was static, one compile per row), and the ids still give other noise."""
    import equinox as eqx

    from sfftac_jax.closed_loop import paper_closed_loop
    from sfftac_jax.montecarlo import split_loop
    from sfftac_jax.plant import paper_true_arm
    from sfftac_jax.uncertainty import box_size
    from tuning.objective import CostWeights

    weights = CostWeights()._replace(digital=DigitalLoop(rate=1000, noise_q=1e-3, noise_qd=0.1), noise_seed=5)
    fn, nominal = deployment.BoxCost(0.03, weights), paper_true_arm()
    loop = eqx.combine(*split_loop(paper_closed_loop("sfftac")))
    x0, p = jax.numpy.asarray([0.21, 2.01, 0.0, 0.0]), jax.numpy.asarray(np.r_[np.ones(box_size(nominal)), 0.25])
    traces, call = [], deployment.BoxCost.__call__
    monkeypatch.setattr(deployment.BoxCost, "__call__", lambda self, *a: traces.append(1) or call(self, *a))
    costs = [float(deployment._box_cost(fn, loop, nominal, x0, p, float(row))[0]) for row in (0, 1, 0)]
    assert len(traces) == 1  # one trace, one compile, for the three calls
    assert costs[0] == costs[2] != costs[1]
