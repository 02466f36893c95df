"""The reference trajectory q_d(t) and its first two derivatives (Section IV).

Each reference also writes q_d(t) as a casadi expression (`casadi`: the optimal-control bound's NLP); casadi is
passed in, never imported here.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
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

    def casadi(self, ca, t):
        """q_d(t) as a (2,) casadi expression of the symbol t."""
        e1, e4 = ca.exp(-t), ca.exp(-4.0 * t)
        return ca.vertcat(1.25 - 1.4 * e1 + 0.35 * e4, 1.25 + e1 - 0.25 * e4)


class ExponentialReference(eqx.Module):
    """q_d(t) = q_f + (q_0 - q_f) (4/3 e^-t - 1/3 e^-4t) per joint: the paper's profile for n joints.

    It starts at q_0 at rest and reaches q_f with the paper's two time constants; PaperReference is this
    profile with q_0 = (0.2, 2.0) and q_f = (1.25, 1.25) rad (tests/test_robots.py checks that).
    """

    q_start: Float[Array, " n"]
    q_final: Float[Array, " n"]

    def __call__(self, t: Float[Array, ""]) -> tuple[Array, Array, Array]:
        """Returns (q_d, qd_d, qdd_d), each (n,)."""
        e1, e4 = jnp.exp(-t), jnp.exp(-4.0 * t)
        step = jnp.asarray(self.q_start) - jnp.asarray(self.q_final)
        return (
            self.q_final + step * (4.0 / 3.0 * e1 - 1.0 / 3.0 * e4),
            step * (-4.0 / 3.0 * e1 + 4.0 / 3.0 * e4),
            step * (4.0 / 3.0 * e1 - 16.0 / 3.0 * e4),
        )

    def casadi(self, ca, t):
        """q_d(t) as an (n,) casadi expression of the symbol t."""
        q0, qf = np.asarray(self.q_start, np.float64), np.asarray(self.q_final, np.float64)
        return ca.DM(qf) + ca.DM(q0 - qf) * (4.0 / 3.0 * ca.exp(-t) - 1.0 / 3.0 * ca.exp(-4.0 * t))
