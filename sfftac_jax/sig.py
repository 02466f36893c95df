"""Fractional powers sig^p(x) = |x|^p sgn(x) (paper Definition 1, eq. 10-11)."""

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike


def sig(x: ArrayLike, p: ArrayLike) -> Array:
    """sig^p(x), elementwise, finite with finite gradients in x and p everywhere.

    `|x|^p` is evaluated as `exp(p log|x|)` on a copy of x in which 0 is replaced by 1 (the
    "double where"), so neither the value nor the reverse-mode cotangent sees log(0) or 0^(p-1).
    At x = 0 exactly the value is 0 and both partial derivatives are taken as 0 (the subgradient
    for p > 1; for p < 1 the true derivative is +inf, which no integrator can use). Near 0 the
    derivative p |x|^(p-1) is large but finite for every nonzero float64.
    """
    return _sig(jnp.asarray(x), jnp.asarray(p))


def _parts(x, p):
    """(sig^p(x), |x|^p, log|x|, |x|, x != 0) with 0 replaced by 1 inside |x| and log|x|."""
    ax = jnp.abs(x)
    nonzero = ax > 0
    safe = jnp.where(nonzero, ax, 1.0)
    log_ax = jnp.log(safe)
    mag = jnp.exp(p * log_ax)
    return jnp.where(nonzero, jnp.sign(x) * mag, 0.0), mag, log_ax, safe, nonzero


@jax.custom_jvp
def _sig(x, p):
    return _parts(x, p)[0]


@functools.partial(_sig.defjvp, symbolic_zeros=True)
def _sig_jvp(primals, tangents):
    # The derivative from the value's own |x|^p and log|x|: d/dx = p |x|^p / |x|, d/dp = sig^p(x) log|x|.
    # Differentiating exp(p log|x|) gives the same numbers, but XLA then keeps more of the intermediate
    # results as buffers of their own (a kernel each on a CPU): with this rule the digital tuner's gradient
    # program is measurably shorter (benchmarks/RESULTS.md, section 3).
    x, p = primals
    dx, dp = tangents
    out, mag, log_ax, safe, nonzero = _parts(x, p)
    d = jnp.zeros(jnp.broadcast_shapes(jnp.shape(x), jnp.shape(p)), out.dtype)
    if not isinstance(dx, SymbolicZero):
        d = d + (p * mag / safe) * dx
    if not isinstance(dp, SymbolicZero):
        d = d + (out * log_ax) * dp
    return out, jnp.where(nonzero, d, 0.0)
