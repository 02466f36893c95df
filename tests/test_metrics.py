"""The shared metrics (docs/metrics.md) on hand-made traces."""

import math
from types import SimpleNamespace

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sfftac_jax.metrics import (
    ise,
    ise_per_joint,
    peak_abs,
    settling_time,
    steady_state_error,
    summarize,
    tracking_error,
)

TOL = 0.01
T = np.arange(11) * 0.1  # 0, 0.1, ..., 1.0


def settling_time_by_definition(t, err, tol):
    """The earliest grid time from which err <= tol at every later grid time, written as a loop."""
    for i in range(len(t)):
        if all(e <= tol for e in err[i:]):
            return t[i]
    return math.inf


def test_never_settles_is_inf():
    err = np.full(T.shape, 0.5)
    assert settling_time(T, err, TOL) == math.inf


def test_inside_until_the_last_sample_is_not_settled():
    err = np.zeros(T.shape)
    err[-1] = 2 * TOL
    assert settling_time(T, err, TOL) == math.inf


def test_settled_from_the_first_sample():
    err = np.full(T.shape, TOL / 2)
    assert settling_time(T, err, TOL) == 0.0


def test_on_the_band_edge_counts_as_inside():
    err = np.full(T.shape, TOL)
    assert settling_time(T, err, TOL) == 0.0


def test_late_reentry_counts_not_the_first_entry():
    # In the band at t = 0.1-0.3, out at 0.4-0.6, in again from 0.7 on.
    err = np.array([1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    assert float(settling_time(T, err, TOL)) == pytest.approx(0.7)


def test_settles_at_the_last_sample():
    err = np.full(T.shape, 1.0)
    err[-1] = 0.0
    assert float(settling_time(T, err, TOL)) == pytest.approx(1.0)


def test_nan_counts_as_outside_the_band():
    err = np.zeros(T.shape)
    err[5] = np.nan
    assert float(settling_time(T, err, TOL)) == pytest.approx(0.6)
    err[-1] = np.nan
    assert settling_time(T, err, TOL) == math.inf


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, st.integers(1, 30), elements=st.sampled_from([0.0, 0.005, 0.01, 0.02, np.nan, np.inf])))
def test_settling_time_matches_the_definition(err):
    t = np.arange(err.shape[0]) * 0.01
    assert float(settling_time(t, err, TOL)) == settling_time_by_definition(t, err, TOL)


def test_settling_time_vmaps_like_a_loop():
    rng = np.random.default_rng(0)
    errs = rng.choice([0.0, 1.0], size=(5, T.shape[0]), p=[0.7, 0.3])
    batched = jax.vmap(lambda e: settling_time(jnp.asarray(T), e, TOL))(jnp.asarray(errs))
    assert np.array_equal(np.asarray(batched), [settling_time_by_definition(T, e, TOL) for e in errs])


def test_tracking_error_is_the_largest_joint_error():
    z1 = np.array([[0.1, -0.3], [-0.2, 0.05], [0.0, 0.0]])
    np.testing.assert_array_equal(tracking_error(z1), [0.3, 0.2, 0.0])


def test_ise_matches_the_analytic_integral():
    # z1 = (sin t, e^-t) on [0, 2]: integral of sin^2 t + e^-2t = t/2 - sin(2t)/4 + (1 - e^-2t)/2.
    t = np.arange(2001) * 1e-3
    z1 = np.stack([np.sin(t), np.exp(-t)], axis=1)
    exact = np.array([1.0 - math.sin(4.0) / 4, (1 - math.exp(-4.0)) / 2])
    # The trapezoidal error is h^2/12 * |f'(2) - f'(0)| < 1e-7 for h = 1e-3.
    np.testing.assert_allclose(ise_per_joint(t, z1), exact, atol=1e-6)
    assert float(ise(t, z1)) == pytest.approx(exact.sum(), abs=1e-6)


def test_ise_of_a_constant_error_is_exact():
    t = np.arange(101) * 0.01
    z1 = np.full((101, 2), 0.5)
    assert float(ise(t, z1)) == pytest.approx(2 * 0.25 * 1.0, rel=1e-12)


@pytest.mark.parametrize("t1", [10.0, 5.0])
def test_steady_state_error_is_the_rms_over_the_last_two_seconds(t1):
    t = np.arange(round(t1 / 0.01) + 1) * 0.01
    # Large outside the window, so a window that starts too early shows; err = t inside it.
    err = np.where(t < t1 - 2 - 1e-9, 100.0, t)
    inside = t >= t1 - 2 - 1e-9
    assert inside.sum() == 201  # t1 - 2, ..., t1 on the 0.01 s grid, both ends included
    expected = math.sqrt(np.mean(t[inside] ** 2))
    assert float(steady_state_error(t, err)) == pytest.approx(expected, rel=1e-12)


def test_peak_abs_takes_the_magnitude_per_joint():
    u = np.array([[1.0, -5.0], [-3.0, 2.0], [0.5, 4.0]])
    np.testing.assert_array_equal(peak_abs(u), [3.0, 5.0])


def test_summarize_agrees_with_the_metric_functions():
    t = np.arange(301) * 0.01
    z1 = np.stack([0.5 * np.exp(-3 * t), -0.2 * np.exp(-t)], axis=1)
    u = np.stack([np.cos(t), -2 * np.sin(t)], axis=1)
    s = summarize(SimpleNamespace(t=t, z1=z1, u=u), TOL)
    err = np.max(np.abs(z1), axis=1)
    assert s["settling_time"] == settling_time_by_definition(t, err, TOL)
    assert s["settling_time_per_joint"] == [settling_time_by_definition(t, np.abs(z1[:, i]), TOL) for i in (0, 1)]
    assert s["ise"] == pytest.approx(np.trapezoid(np.sum(z1**2, axis=1), t))
    assert s["peak_abs_u"] == pytest.approx([1.0, 2.0], abs=1e-4)
