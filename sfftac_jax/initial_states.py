"""The Monte-Carlo default distribution of initial states (shared by montecarlo and the tuner)."""

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

Q_RANGE = (-math.pi, math.pi)
"""Default range of each q_i(0) [rad]."""
QD_RANGE = (-1.0, 1.0)
"""Default range of each qd_i(0) [rad/s]."""
STATE_MAX = 100.0
"""Largest |q_i(0)| [rad] and |qd_i(0)| [rad/s] a command accepts (--ics, --q-range, --qd-range): 16 turns and 30x
the default speeds; 1e300 ran to meaningless results (z1 = q - q_d is not wrapped, so every rad is tracked back)."""


def sample_initial_states(
    key: PRNGKeyArray,
    n_samples: int,
    n_joints: int = 2,
    q_range: tuple[float, float] = Q_RANGE,
    qd_range: tuple[float, float] = QD_RANGE,
) -> Float[Array, "N 2n"]:
    """Rows [q_1..q_n, qd_1..qd_n], q uniform in q_range^n and qd uniform in qd_range^n."""
    kq, kqd = jax.random.split(key)
    q = jax.random.uniform(kq, (n_samples, n_joints), minval=q_range[0], maxval=q_range[1], dtype=jnp.float64)
    qd = jax.random.uniform(kqd, (n_samples, n_joints), minval=qd_range[0], maxval=qd_range[1], dtype=jnp.float64)
    return jnp.concatenate([q, qd], axis=1)
