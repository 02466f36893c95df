"""Plant uncertainty: the sampled plants, (state, plant) rollouts against a Python loop of single
rollouts, and spread 0 reproducing the nominal rollout exactly."""

import jax
import numpy as np
import pytest

from sfftac_jax import PAPER_CASES, paper_closed_loop
from sfftac_jax.batch import rollout_metrics
from sfftac_jax.montecarlo import run_rollouts
from sfftac_jax.plant import paper_true_arm
from sfftac_jax.uncertainty import (
    PLANT_FIELDS,
    PlantSpread,
    check_spread,
    parse_payload,
    plant_row,
    plants_to_arrays,
    sample_heavy_plants,
    sample_plants,
)

T1 = 0.5
X0S = np.array([PAPER_CASES[1], PAPER_CASES[2], [-2.0, 1.5, 0.5, -0.5], [0.3, -2.8, -1.0, 1.0]])


def test_spread_zero_gives_the_true_plant_exactly():
    plants = sample_plants(jax.random.PRNGKey(0), 5, PlantSpread())
    true = paper_true_arm()
    for f in PLANT_FIELDS:
        np.testing.assert_array_equal(getattr(plants, f), np.full(5, getattr(true, f)))


def check_fills(p, factors, m2_range, m2_mean):
    """Plants (arrays of `plants_to_arrays`) whose m1, J1, J2 factors fill `factors`, whose m2 (with the payload)
    lies in `m2_range` with mean `m2_mean`, and whose lengths and g are the true arm's."""
    true = paper_true_arm()
    lo, hi = factors
    for f in ("m1", "J1", "J2"):
        r = p[f] / getattr(true, f)
        assert r.min() >= lo and r.max() <= hi and r.min() < lo + 0.01 and r.max() > hi - 0.01
    assert p["m2"].min() >= m2_range[0] and p["m2"].max() <= m2_range[1]
    assert p["m2"].mean() == pytest.approx(m2_mean, abs=0.01)
    for f in ("l1", "l2", "g"):
        np.testing.assert_array_equal(p[f], getattr(true, f))


def test_sampled_plants_lie_in_their_ranges_and_fill_them():
    n, spread = 4000, PlantSpread(0.2, (0.1, 0.5))
    p = plants_to_arrays(sample_plants(jax.random.PRNGKey(1), n, spread), prefix="")
    # m2 = 0.5 * U[0.8, 1.2] + U[0.1, 0.5]: in [0.5, 1.1], with the mean 0.5 + 0.3
    check_fills(p, (0.8, 1.2), (0.5, 1.1), 0.8)
    # independent factors: m1 and J1 uncorrelated
    assert abs(np.corrcoef(p["m1"], p["J1"])[0, 1]) < 0.05


def test_heavy_plants_fill_the_heavy_half_of_the_box():
    n, spread = 4000, PlantSpread(0.2, (0.1, 0.5))
    p = plants_to_arrays(sample_heavy_plants(jax.random.PRNGKey(1), n, spread), prefix="")
    # m2 = 0.5 * U[1, 1.2] + U[0.3, 0.5]: in [0.8, 1.1], with the mean 0.55 + 0.4
    check_fills(p, (1.0, 1.2), (0.8, 1.1), 0.95)
    again = plants_to_arrays(sample_heavy_plants(jax.random.PRNGKey(1), n, spread), prefix="")
    np.testing.assert_array_equal(again["m1"], p["m1"])


@pytest.mark.parametrize("bad", [-0.01, 1.0, 1.5, float("nan")])
def test_bad_spread(bad):
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        check_spread(bad)


@pytest.mark.parametrize(
    "text, message",
    [("0.5", "expected LO:HI"), ("1:2:3", "expected LO:HI"), ("a:1", "numbers"), ("-0.1:0.5", "negative"),
     ("0.5:0.1", "reversed"), ("0:inf", "finite")],
)
def test_bad_payload(text, message):
    with pytest.raises(ValueError, match=message):
        parse_payload(text)


def test_payload_parses():
    assert parse_payload("0:0.5") == (0.0, 0.5) and parse_payload("0.2:0.2") == (0.2, 0.2)


@pytest.mark.parametrize("engine", ["queue", "map"])
def test_state_plant_rollouts_equal_a_loop_of_single_rollouts(engine):
    plants = sample_plants(jax.random.PRNGKey(2), len(X0S), PlantSpread(0.3, (0.0, 0.5)))
    loop = paper_closed_loop("sfftac")
    batch = run_rollouts(loop, X0S, T1, plants=plants, chunk=4, lanes=2, engine=engine, progress=False).metrics
    # Vmapped lanes and a lone solve differ in the last bits, which the adaptive solve amplifies to
    # its own accuracy (tests/test_montecarlo.py); a swapped plant or state changes ISE by > 1e-3.
    for i, x0 in enumerate(X0S):
        one = rollout_metrics(loop.with_plant(plant_row(plants, i)), x0, T1)
        np.testing.assert_allclose(batch["ise"][i], one["ise"], rtol=1e-6)
        np.testing.assert_allclose(batch["err"][i], one["err"], rtol=1e-5, atol=1e-6)
    # the plants matter: the same states on the true plant give other errors
    nominal = run_rollouts(loop, X0S, T1, chunk=4, lanes=2, engine=engine, progress=False).metrics
    assert np.all(np.abs(batch["ise"] - nominal["ise"]) > 1e-3 * nominal["ise"])


def test_spread_zero_reproduces_the_nominal_run_exactly():
    loop = paper_closed_loop("sfftac")
    plants = sample_plants(jax.random.PRNGKey(3), len(X0S), PlantSpread(0.0, (0.0, 0.0)))
    a = run_rollouts(loop, X0S, T1, plants=plants, chunk=4, progress=False).metrics
    b = run_rollouts(loop, X0S, T1, chunk=4, progress=False).metrics
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_plants_with_the_wrong_batch_size_are_an_error():
    plants = sample_plants(jax.random.PRNGKey(0), 3, PlantSpread(0.1))
    with pytest.raises(ValueError, match="leading axis of 4"):
        run_rollouts(paper_closed_loop("sfftac"), X0S, T1, plants=plants, progress=False)
