"""sig^p(x) = |x|^p sgn(x): values, and gradients in x and p that stay finite at and near 0."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from sfftac_jax.sig import sig

# Below 1 (gamma1, 2 - Gamma2) and above 1 (gamma2, Gamma1), as the controllers use them.
POWERS = [1 / 3, 5 / 9, 0.999, 1.0, 7 / 5, 5 / 3, 2.0]

d_dx = jax.jit(jax.vmap(jax.grad(sig, argnums=0)))
d_dp = jax.jit(jax.vmap(jax.grad(sig, argnums=1)))
value = jax.jit(sig)


def test_value_is_signed_power_elementwise():
    x = np.array([-2.5, -1.0, -1e-12, 0.0, 1e-300, 0.3, 4.0])
    for p in POWERS:
        want = np.array([math.copysign(abs(xi) ** p, xi) if xi != 0 else 0.0 for xi in x])
        # exp(p log|x|) carries a relative rounding error of about |p log|x|| eps (1e-13 at 1e-300).
        np.testing.assert_allclose(np.asarray(value(x, p)), want, rtol=1e-12, atol=0)


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(-1e6, 1e6, allow_nan=False, allow_subnormal=False),
    p=st.floats(0.05, 3.0),
)
def test_value_and_gradients_match_analytic_away_from_zero(x, p):
    assume(abs(x) >= 1e-100)  # below, |x|^p can underflow (see the next test)
    ax = abs(x)
    sgn = math.copysign(1.0, x)
    np.testing.assert_allclose(float(value(x, p)), sgn * ax**p, rtol=1e-12)
    np.testing.assert_allclose(float(d_dx(np.array([x]), np.array([p]))[0]), p * ax ** (p - 1), rtol=1e-12)
    np.testing.assert_allclose(
        float(d_dp(np.array([x]), np.array([p]))[0]), sgn * ax**p * math.log(ax), rtol=1e-12, atol=1e-300
    )


@pytest.mark.parametrize("p", POWERS)
def test_gradients_finite_at_and_near_zero(p):
    x = np.array([0.0, -0.0, 1e-300, -1e-300, 1e-12, -1e-12])
    ps = np.full_like(x, p)
    gx, gp = np.asarray(d_dx(x, ps)), np.asarray(d_dp(x, ps))
    assert np.all(np.isfinite(gx)) and np.all(np.isfinite(gp))
    assert gx[0] == 0.0 and gp[0] == 0.0 and gx[1] == 0.0 and gp[1] == 0.0
    nonzero = x != 0
    ax = np.abs(x[nonzero])
    # Away from x = 0 exactly the gradients are the analytic ones, however large. For p > 1 at
    # 1e-300, |x|^p underflows to 0 and so does the computed derivative (the true one is 1e-120).
    np.testing.assert_allclose(gx[nonzero], p * ax ** (p - 1), rtol=1e-12, atol=1e-100)
    np.testing.assert_allclose(gp[nonzero], np.sign(x[nonzero]) * ax**p * np.log(ax), rtol=1e-12, atol=1e-100)


def test_gradients_finite_under_jit_of_a_composite():
    """A reverse pass through a sum of sig terms at 0 (as in abar at z1 = 0) stays finite."""

    def abar(z, g1, g2):
        return jnp.sum(z + 2.0 * sig(z, g1) + 2.0 * sig(z, g2))

    grads = jax.jit(jax.grad(abar, argnums=(0, 1, 2)))(jnp.zeros(2), 5 / 9, 7 / 5)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    np.testing.assert_array_equal(np.asarray(grads[0]), [1.0, 1.0])


def test_forward_and_reverse_mode_agree_with_the_analytic_derivative():
    """sig's own JVP rule (jax.custom_jvp) in forward mode, with tangents in x and p together, and its
    transpose in reverse mode, against p |x|^(p-1) dx + sig^p(x) log|x| dp; 0 at x = 0."""
    x = np.array([-2.5, -1e-3, 0.0, 0.7, 3.0])
    dx = np.array([0.3, -1.0, 2.0, 0.5, -0.2])
    w = np.array([1.0, -2.0, 0.5, 3.0, 1.5])
    for p in POWERS:
        dp = 0.4
        _, d = jax.jvp(sig, (jnp.asarray(x), jnp.float64(p)), (jnp.asarray(dx), jnp.float64(dp)))
        ax = np.abs(x)
        with np.errstate(divide="ignore", invalid="ignore"):
            want = np.where(ax > 0, p * ax ** (p - 1) * dx + np.sign(x) * ax**p * np.log(ax) * dp, 0.0)
        np.testing.assert_allclose(np.asarray(d), want, rtol=1e-12, atol=0)
        g_x, g_p = jax.grad(lambda x, p: jnp.dot(w, sig(x, p)), argnums=(0, 1))(jnp.asarray(x), jnp.float64(p))
        with np.errstate(divide="ignore", invalid="ignore"):
            want_x = np.where(ax > 0, w * p * ax ** (p - 1), 0.0)
            want_p = np.sum(np.where(ax > 0, w * np.sign(x) * ax**p * np.log(ax), 0.0))
        np.testing.assert_allclose(np.asarray(g_x), want_x, rtol=1e-12)
        np.testing.assert_allclose(float(g_p), want_p, rtol=1e-12)
