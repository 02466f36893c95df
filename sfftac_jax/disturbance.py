"""The external disturbance d(t) of Section IV.

Each disturbance also writes d(t) as a casadi expression (`casadi`: the optimal-control bound's NLP, which keeps
the terms its `disturbance=` names, optimal_control.DISTURBANCES); casadi is passed in, never imported here.
"""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import trig


class PaperDisturbance(eqx.Module):
    """d1 = 0.5 sin(200 pi t) + 2 sin t, d2 = 0.5 sin(200 pi t) + cos 2t [N m], times `scale`.

    `scale = 0` switches it off without changing the compiled program's shape.
    """

    scale: float = 1.0

    def __call__(self, t: Float[Array, ""]) -> Float[Array, " 2"]:
        hf = 0.5 * trig.sin(200.0 * jnp.pi * t)
        return self.scale * jnp.array([hf + 2.0 * trig.sin(t), hf + trig.cos(2.0 * t)])

    def casadi(self, ca, t, slow: bool, fast: bool):
        """d(t) as a (2,) casadi expression of the symbol t: 2 sin t, cos 2t if slow, plus the 100 Hz
        0.5 sin(200 pi t) if fast (`scale` is not applied: the bound names the terms it keeps)."""
        d = ca.vertcat(2.0 * ca.sin(t), ca.cos(2.0 * t)) if slow else ca.DM.zeros(2)
        return d + 0.5 * ca.sin(200.0 * math.pi * t) if fast else d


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
        return self.scale * (self.hf * trig.sin(200.0 * jnp.pi * t) + self.lf * trig.sin(self.omega * t + self.phase))

    def casadi(self, ca, t, slow: bool, fast: bool):
        """d(t) as an (n,) casadi expression of the symbol t: the lf terms if slow, the hf terms if fast
        (`scale` is not applied: the bound names the terms it keeps)."""
        n = np.shape(self.hf)[0]
        out = ca.DM.zeros(n)
        if slow:
            out = out + ca.DM(np.asarray(self.lf, np.float64)) * ca.sin(ca.DM(np.asarray(self.omega, np.float64)) * t
                                                                        + ca.DM(np.asarray(self.phase, np.float64)))
        if fast:
            out = out + ca.DM(np.asarray(self.hf, np.float64)) * ca.sin(200.0 * math.pi * t)
        return out
