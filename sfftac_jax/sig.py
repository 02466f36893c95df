"""Fractional powers sig^p(x) = |x|^p sgn(x) (paper Definition 1, eq. 10-11)."""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike


def sig(x: ArrayLike, p: ArrayLike) -> Array:
    """sig^p(x), elementwise, finite with finite gradients in x and p everywhere.

    `|x|^p` is evaluated as `exp(p log|x|)` on a copy of x in which 0 is replaced by 1 (the
    "double where"), so neither the value nor the reverse-mode cotangent sees log(0) or 0^(p-1).
    At x = 0 exactly the value is 0 and both partial derivatives are taken as 0 (the subgradient
    for p > 1; for p < 1 the true derivative is +inf, which no integrator can use). Near 0 the
    derivative p |x|^(p-1) is large but finite for every nonzero float64.
    """
    x = jnp.asarray(x)
    ax = jnp.abs(x)
    nonzero = ax > 0
    safe = jnp.where(nonzero, ax, 1.0)
    return jnp.where(nonzero, jnp.sign(x) * jnp.exp(p * jnp.log(safe)), 0.0)
