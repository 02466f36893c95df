"""The external disturbance d(t) of Section IV."""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class PaperDisturbance(eqx.Module):
    """d1 = 0.5 sin(200 pi t) + 2 sin t, d2 = 0.5 sin(200 pi t) + cos 2t [N m], times `scale`.

    `scale = 0` switches it off without changing the compiled program's shape.
    """

    scale: float = 1.0

    def __call__(self, t: Float[Array, ""]) -> Float[Array, " 2"]:
        hf = 0.5 * jnp.sin(200.0 * jnp.pi * t)
        return self.scale * jnp.array([hf + 2.0 * jnp.sin(t), hf + jnp.cos(2.0 * t)])


class JointDisturbance(eqx.Module):
    """d_i = hf_i sin(200 pi t) + lf_i sin(omega_i t + phase_i) [N m] for n joints, times `scale`.

    PaperDisturbance is hf = (0.5, 0.5), lf = (2, 1), omega = (1, 2), phase = (0, pi/2).
    """

    hf: Float[Array, " n"]
    lf: Float[Array, " n"]
    omega: Float[Array, " n"]
    phase: Float[Array, " n"]
    scale: float = 1.0

    def __call__(self, t: Float[Array, ""]) -> Float[Array, " n"]:
        return self.scale * (self.hf * jnp.sin(200.0 * jnp.pi * t) + self.lf * jnp.sin(self.omega * t + self.phase))
