"""NSFTSMC: the paper's nonsingular fast terminal sliding-mode baseline (eq. 58-59).

As docs/equations.md reads it: the last term of S is sig^Gamma2(ed), not of z1 (a typo), and the torque
is saturated at the same u_max as SFFTAC's for a fair comparison.
"""

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike

from ..parameters import POSITIVE
from ..plant import AbstractManipulator
from ..sig import sig
from .base import AbstractController, ControlOutput


class NSFTSMCParams(eqx.Module):
    """NSFTSMC baseline parameters (eq. 58-59), the paper's values."""

    Gamma1: ArrayLike = 2.0
    Gamma2: ArrayLike = 5.0 / 3.0
    b0: ArrayLike = 2.0
    b1: ArrayLike = 0.5
    b2: ArrayLike = 0.3
    zeta1: ArrayLike = 1.0
    zeta2: ArrayLike = 2.0
    delta: ArrayLike = 0.01
    u_max: ArrayLike = 30.0


class NSFTSMC(AbstractController):
    """tau = -M0 [zeta2 S + (rho + zeta1) S / (||S|| + delta) + F
    + Gamma2^-1 (1 + Gamma1 |e|^(Gamma1 - 1)) sig^(2 - Gamma2)(ed)], eq. (58). No own state."""

    params: NSFTSMCParams
    nominal: AbstractManipulator

    name = "nsftsmc"
    label = "NSFTSMC"
    params_class = NSFTSMCParams
    # The paper's conditions on the surface (eq. 58): 1 < Gamma2 < 2, Gamma1 > Gamma2 (checked as > 1 here,
    # which keeps |e|^(Gamma1 - 1) finite); the uncertainty bound b0 + b1 |q| + b2 |qd|^2 is nonnegative.
    admissible = {"Gamma1": (1.0, False, math.inf, False), "Gamma2": (1.0, False, 2.0, False),
                  "b0": (0.0, True, math.inf, False), "b1": (0.0, True, math.inf, False),
                  "b2": (0.0, True, math.inf, False), "zeta1": POSITIVE, "zeta2": POSITIVE, "delta": POSITIVE,
                  "u_max": POSITIVE}
    # delta and Gamma2 are held at the paper's values: they set how smooth the switching is (S / (||S|| + delta),
    # sig^(2 - Gamma2)(ed)), and a tuner that shrinks them buys ISE with chattering that no actuator follows. Tuned,
    # delta fell and the held-out continuous solve of one iterate took 10 min and failed (docs/fair_table.md).
    tunable = ("Gamma1", "b0", "zeta1", "zeta2")

    def __call__(self, t, q, qd, s, ref, saturation):
        p = self.params
        q_d, qd_d, qdd_d = ref
        e = q - q_d
        ed = qd - qd_d
        S = e + sig(e, p.Gamma1) + sig(ed, p.Gamma2)

        M0 = self.nominal.mass_matrix(q)
        F = -self.nominal.solve_mass(M0, self.nominal.bias(q, qd)) - qdd_d
        # ||M0^-1||_2 = 1 / lambda_min(M0) for a symmetric positive definite M0.
        rho = (p.b0 + p.b1 * jnp.linalg.norm(q) + p.b2 * jnp.sum(qd**2)) / self.nominal.min_mass_eigenvalue(M0)
        reaching = (
            p.zeta2 * S
            + (rho + p.zeta1) * S / (jnp.linalg.norm(S) + p.delta)
            + F
            + (1.0 + p.Gamma1 * jnp.abs(e) ** (p.Gamma1 - 1.0)) * sig(ed, 2.0 - p.Gamma2) / p.Gamma2
        )
        v = -self.nominal.mass_times(M0, reaching)
        return ControlOutput(v=v, state_dot=s, z2=S)  # s has size 0
