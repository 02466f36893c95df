"""NSFTSMC: the paper's nonsingular fast terminal sliding-mode baseline (eq. 58-59).

As docs/equations.md reads it: the last term of S is sig^Gamma2(ed), not of z1 (a typo), and the torque
is saturated at the same u_max as SFFTAC's for a fair comparison.
"""

import jax.numpy as jnp

from ..gains import NSFTSMCParams
from ..plant import AbstractManipulator
from ..sig import sig
from .base import AbstractController, ControlOutput


class NSFTSMC(AbstractController):
    """tau = -M0 [zeta2 S + (rho + zeta1) S / (||S|| + delta) + F
    + Gamma2^-1 (1 + Gamma1 |e|^(Gamma1 - 1)) sig^(2 - Gamma2)(ed)], eq. (58)."""

    params: NSFTSMCParams
    nominal: AbstractManipulator

    @property
    def u_max(self):
        return self.params.u_max

    def __call__(self, t, q, qd, theta_hat, eta, ref, saturation):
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
        return ControlOutput(
            v=v, theta_hat_dot=jnp.zeros_like(theta_hat), eta_dot=jnp.zeros_like(eta), z2=S
        )
