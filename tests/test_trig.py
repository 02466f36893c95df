"""sincos (sfftac_jax/trig.py), the sin and cos of every arm and disturbance, against NumPy's."""

import jax
import jax.numpy as jnp
import numpy as np

from sfftac_jax.trig import cos, sin, sincos


def _ulps(got, want):
    return np.abs(np.asarray(got) - want) / np.spacing(np.maximum(np.abs(want), np.finfo(float).tiny))


def test_sincos_within_two_ulp_of_numpy():
    """Random angles and times up to 1e5 (the disturbance's 200 pi t reaches 6.3e3 at 10 s), multiples of pi/4
    (the quadrant boundaries, where the reduction must keep its digits near a zero of sin or cos), and tiny
    arguments; jitted and vmapped, as the vector fields call it."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-10, 10, 20000), rng.uniform(-7000, 7000, 20000), rng.uniform(-1e5, 1e5, 10000),
                        np.arange(-2000, 2000) * np.pi / 4, np.arange(-200, 200) * np.pi / 2 + 1e-9,
                        [0.0, -0.0, 1e-300, -1e-12, 1e-8, np.pi / 4, -np.pi / 4]])
    s, c = jax.jit(jax.vmap(sincos))(jnp.asarray(x))
    assert _ulps(s, np.sin(x)).max() <= 2
    assert _ulps(c, np.cos(x)).max() <= 2
    # Op by op (not fused, so without the fused code's multiply-adds) the same bound holds.
    assert _ulps(sin(x), np.sin(x)).max() <= 2
    assert _ulps(cos(x), np.cos(x)).max() <= 2


def test_sincos_derivatives_forward_and_reverse():
    x = jnp.asarray(np.random.default_rng(1).uniform(-20, 20, 64))
    for f, df in ((sin, np.cos), (cos, lambda v: -np.sin(v))):
        fwd = jax.vmap(jax.jacfwd(f))(x)
        rev = jax.vmap(jax.grad(f))(x)
        np.testing.assert_allclose(np.asarray(fwd), df(np.asarray(x)), rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(np.asarray(rev), df(np.asarray(x)), rtol=1e-14, atol=1e-15)
