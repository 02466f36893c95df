"""The reference trajectory q_d(t) and its first two derivatives (Section IV)."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class PaperReference(eqx.Module):
    """q1d = 1.25 - 1.4 e^-t + 0.35 e^-4t, q2d = 1.25 + e^-t - 0.25 e^-4t [rad]."""

    def __call__(self, t: Float[Array, ""]) -> tuple[Array, Array, Array]:
        """Returns (q_d, qd_d, qdd_d), each (2,)."""
        e1, e4 = jnp.exp(-t), jnp.exp(-4.0 * t)
        q = jnp.array([1.25 - 1.4 * e1 + 0.35 * e4, 1.25 + e1 - 0.25 * e4])
        qd = jnp.array([1.4 * e1 - 1.4 * e4, -e1 + e4])
        qdd = jnp.array([-1.4 * e1 + 5.6 * e4, e1 - 4.0 * e4])
        return q, qd, qdd
