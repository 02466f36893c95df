"""The settling-time bounds: hand-computed rates, T* against Lemma 1 and against the ODE itself."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sfftac_jax.bounds import (
    bounds_summary,
    check_zeta,
    fixed_time_rates,
    least_bound,
    lemma1_bound,
    t_max,
    t_star,
)
from sfftac_jax.gains import SFFTACGains


def test_paper_rates_by_hand():
    # gamma1 = 5/9, gamma2 = 7/5: rho1 = 7/9, rho2 = 6/5. With k2 = l2 = 2, lbar2 = 2^(7/9) 2 > c3^rho1 = 1,
    # so mu1 = 1. With k3 = l3 = 2, n = 2: lbar3 = 2^(-1/5) 2^(6/5) 2 = 4 > c4 g2 / (c2 (1 + g2)) = 7/6.
    r = fixed_time_rates(SFFTACGains())
    assert r.rho1 == pytest.approx(7 / 9)
    assert r.rho2 == pytest.approx(6 / 5)
    assert r.mu1 == pytest.approx(1.0)
    assert r.mu2 == pytest.approx(7 / 6)
    # T_max = 1 / (zeta mu1 (1 - rho1)) + 1 / (zeta mu2 (rho2 - 1)) = (9/2 + 30/7) / zeta.
    for zeta in (0.25, 0.5, 0.9):
        assert t_max(SFFTACGains(), zeta) == pytest.approx((4.5 + 30 / 7) / zeta)


def test_rates_take_the_other_branch_of_each_min():
    # c3 large and k2 small: mu1 = lbar2 = 2^rho1 k2; c4 large and lambda3 small: mu2 = lbar3 from lambda3.
    g = SFFTACGains(k2=0.5, c3=100.0, lambda3=0.1, c4=100.0)
    r = fixed_time_rates(g)
    assert r.mu1 == pytest.approx(2 ** (7 / 9) * 0.5)
    assert r.mu2 == pytest.approx(0.1 * 2 ** (6 / 5) * 2 ** ((1 - 1.4) / 2))


def test_least_bound_matches_the_reflection_formula_and_lies_below_lemma1():
    rng = np.random.default_rng(0)
    for _ in range(200):
        a, b = rng.uniform(0.05, 20.0, 2)
        p, q = rng.uniform(0.05, 0.95), rng.uniform(1.05, 4.0)
        m_p = (1 - p) / (q - p)
        # m_p + m_q = 1, so Gamma(m_p) Gamma(m_q) = pi / sin(pi m_p).
        expected = math.pi / math.sin(math.pi * m_p) / (a * (q - p)) * (a / b) ** m_p
        assert least_bound(a, b, p, q) == pytest.approx(expected, rel=1e-12)
        assert least_bound(a, b, p, q) <= lemma1_bound(a, b, p, q)


def settling_time_of_ode(a, b, p, q, v0):
    """Time for V' = -a V^p - b V^q to bring V from v0 to 0, integrated in w = V^(1-p):
    w' = -(1-p) (a + b w^((q-p)/(1-p))), smooth up to and through w = 0, where V^p is not."""
    k = (q - p) / (1 - p)

    def rhs(_, w):
        return [-(1 - p) * (a + b * max(w[0], 0.0) ** k)]

    def reached(_, w):
        return w[0]

    reached.terminal = True
    sol = solve_ivp(rhs, (0.0, 1e3), [v0 ** (1 - p)], events=reached, rtol=1e-12, atol=1e-14, method="DOP853")
    assert sol.status == 1
    return float(sol.t_events[0][0])


@pytest.mark.parametrize("a, b, p, q", [(1.0, 7 / 6, 7 / 9, 6 / 5), (2.0, 0.3, 0.5, 2.0)])
def test_settling_time_of_the_ode_approaches_the_least_bound(a, b, p, q):
    t_star_ = least_bound(a, b, p, q)
    times = [settling_time_of_ode(a, b, p, q, v0) for v0 in (1e2, 1e6, 1e12, 1e40)]
    assert all(t2 > t1 for t1, t2 in zip(times, times[1:], strict=False))
    for v0, t in zip((1e2, 1e6, 1e12, 1e40), times, strict=True):
        # What is left from v0 to infinity is at most the integral of dV / (b V^q).
        assert 0.0 < t_star_ - t <= v0 ** (1 - q) / (b * (q - 1)) * (1 + 1e-6) + 1e-8
    assert times[-1] == pytest.approx(t_star_, rel=1e-6)
    assert t_star_ < lemma1_bound(a, b, p, q)


def test_summary_and_checks():
    s = bounds_summary(SFFTACGains(), 0.5)
    assert s["T_max"] == pytest.approx(2 * s["T_max_zeta_to_1"])
    assert s["T_star"] == pytest.approx(2 * s["T_star_zeta_to_1"])
    assert s["T_star"] == pytest.approx(t_star(SFFTACGains(), 0.5))
    assert s["T_star"] < s["T_max"]
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="zeta"):
            check_zeta(bad)
    with pytest.raises(ValueError):
        lemma1_bound(1.0, 1.0, 1.2, 2.0)
    with pytest.raises(ValueError):
        least_bound(1.0, -1.0, 0.5, 2.0)
