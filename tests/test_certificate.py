"""The certificate of tuned gains: T_max's gradient against central differences where each min is
smooth, and the projection that keeps every proposed point inside T_max <= B."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfftac_jax.bounds import fixed_time_rates, t_max, t_max_array, t_max_branches
from sfftac_jax.gains import SFFTACGains, as_arrays
from tuning.certificate import Certificate
from tuning.params import TUNABLE, Reparam

RATE_KEYS = ("k2", "k3", "lambda2", "lambda3", "gamma1", "gamma2", "c2", "c3", "c4")


def central_difference(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


@pytest.mark.parametrize(
    "gains",
    [
        SFFTACGains(),  # mu1 = c3^rho1, mu2 = the theta_hat branch
        SFFTACGains(k2=0.5, c3=100.0, lambda3=0.1, c4=100.0),  # mu1 = kbar2, mu2 = lbar3 from lambda3
        SFFTACGains(lambda2=0.3, k3=0.2, c4=50.0),  # mu1 = lambda2's branch, mu2 = kbar3
    ],
)
def test_t_max_gradient_matches_central_differences_off_the_ties(gains):
    zeta = 0.5
    g = as_arrays(gains)
    grad = jax.grad(lambda g: t_max_array(g, zeta))(g)
    assert float(t_max_array(g, zeta)) == pytest.approx(t_max(gains, zeta), rel=1e-14)
    for key in RATE_KEYS:
        x = float(getattr(gains, key))
        h = 1e-6 * x

        def f(v, key=key):
            return t_max(SFFTACGains(**{**{k: float(getattr(gains, k)) for k in RATE_KEYS}, key: v}), zeta)

        assert float(getattr(grad, key)) == pytest.approx(central_difference(f, x, h), rel=1e-6, abs=1e-9), key


def test_t_max_gradient_is_zero_for_the_inactive_branch():
    # Paper gains: mu1 = c3^rho1 < kbar2, so k2 and lambda2 do not move T_max (a flat direction).
    r = fixed_time_rates(SFFTACGains())
    assert r.mu1 == pytest.approx(1.0)
    grad = jax.grad(lambda g: t_max_array(g, 0.5))(as_arrays(SFFTACGains()))
    assert float(grad.k2) == 0.0 and float(grad.lambda2) == 0.0 and float(grad.c3) < 0.0


def random_thetas(rp: Reparam, n: int, scale: float, seed: int = 0) -> np.ndarray:
    return rp.start() + scale * np.random.default_rng(seed).standard_normal((n, rp.size))


def test_branches_give_t_max_as_their_max():
    for gains in (SFFTACGains(), SFFTACGains(k2=0.5, c3=100.0, lambda3=0.1, c4=100.0), SFFTACGains(gamma2=3.0)):
        branches = np.asarray(t_max_branches(as_arrays(gains), 0.5))
        assert branches.shape == (3, 3)
        assert branches.max() == pytest.approx(t_max(gains, 0.5), rel=1e-14)


def test_pull_back_restore_and_project_step_always_land_inside():
    rp = Reparam(SFFTACGains())
    cert = Certificate(t_max(SFFTACGains(), 0.5))
    start = rp.start()
    assert cert.feasible(rp, start)
    n_outside = 0
    for theta in random_thetas(rp, 60, 0.7):
        n_outside += not cert.feasible(rp, theta)
        restored = cert.restore(rp, theta, start)
        for point in (cert.pull_back(rp, theta, start), restored, cert.project_step(rp, start, theta)):
            assert cert.t_max(rp, point) <= cert.max_t_max
        if cert.feasible(rp, theta):
            np.testing.assert_array_equal(restored, theta)
    assert n_outside > 10  # the test exercises the projection, not only feasible points


def test_project_step_slides_along_the_boundary():
    # From a point on the boundary, a step with an outward and a tangential part keeps (most of)
    # the tangential part, where the plain pull-back to the segment would lose all of it.
    rp = Reparam(SFFTACGains())
    cert = Certificate(t_max(SFFTACGains(), 0.5))
    theta = rp.start()
    g = cert.grad_log_t_max(rp, theta)
    tangent = np.zeros(rp.size)
    tangent[TUNABLE.index("k1")] = 0.3  # T_max does not depend on k1
    step = tangent + 0.5 * g / np.linalg.norm(g)  # outward: T_max grows along g
    assert not cert.feasible(rp, theta + step)
    projected = cert.project_step(rp, theta, theta + step)
    assert cert.t_max(rp, projected) <= cert.max_t_max
    assert cert.pull_back(rp, theta + step, theta) == pytest.approx(theta, abs=1e-9)
    assert (projected - theta)[TUNABLE.index("k1")] == pytest.approx(0.3, rel=1e-6)
    # and it stays on (or just inside) the boundary rather than retreating into the set
    assert cert.t_max(rp, projected) == pytest.approx(cert.max_t_max, rel=1e-6)


def test_an_inactive_certificate_changes_nothing():
    rp = Reparam(SFFTACGains())
    cert = Certificate(math.inf)
    theta = random_thetas(rp, 1, 3.0)[0]
    assert cert.feasible(rp, theta)
    np.testing.assert_array_equal(cert.project_step(rp, rp.start(), theta), theta)


def test_pull_back_needs_a_feasible_anchor():
    rp = Reparam(SFFTACGains())
    cert = Certificate(1.0)  # the paper gains' 17.6 s is outside
    with pytest.raises(ValueError, match="anchor"):
        cert.pull_back(rp, rp.start() + 1.0, rp.start())


def test_log_t_max_gradient_through_the_reparametrisation():
    rp = Reparam(SFFTACGains(k2=0.5, c3=100.0))
    cert = Certificate(100.0)
    theta = rp.start()
    g = cert.grad_log_t_max(rp, theta)
    h = 1e-6
    for i in range(rp.size):
        e = np.eye(rp.size)[i]
        fd = (math.log(cert.t_max(rp, theta + h * e)) - math.log(cert.t_max(rp, theta - h * e))) / (2 * h)
        if TUNABLE[i] in ("k1", "lambda1", "varpi2"):  # |theta| kink at the start: one-sided, and T_max ignores them
            assert g[i] == 0.0
            continue
        assert g[i] == pytest.approx(fd, rel=1e-5, abs=1e-8), TUNABLE[i]
    assert jnp.isfinite(g).all()
