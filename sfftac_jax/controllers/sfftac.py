"""SFFTAC: singularity-free fixed-time neuro-adaptive control (eq. 21-23, 34-39).

Signs follow docs/equations.md, which corrects the paper's typos from its own Lyapunov proof:
alpha's numerator is abar^2 z1 (eq. 22), F carries -C0 qd (eq. 32), and rho has no leading
minus (eq. 36), so that -z2^T rho <= -z2^T vbar + n varpi2 (Lemma 2) as eq. (40) needs.
"""

import jax.numpy as jnp

from ..gains import SFFTACGains
from ..plant import AbstractManipulator
from ..sig import sig
from .base import AbstractController, ControlOutput


def quadratic_fraction(x, xbar, varpi):
    """xbar^2 x / sqrt(x^2 xbar^2 + varpi^2): the singularity-free form of eq. (22) and (36).

    Behaves like |xbar| sgn(x) outside a layer |x xbar| < varpi and like (xbar^2 / varpi) x inside.
    """
    return xbar**2 * x / jnp.sqrt(x**2 * xbar**2 + varpi**2)


def basis(gains: SFFTACGains, Z):
    """Sigmoid basis Phi(Z) = s1 / (s2 + exp(-Z / s3)) + s4 of eq. (34), elementwise over Z = [q; qd]."""
    return gains.sigma1 / (gains.sigma2 + jnp.exp(-Z / gains.sigma3)) + gains.sigma4


class SFFTAC(AbstractController):
    """The paper's controller with its adaptive law theta_hat and auxiliary system eta."""

    gains: SFFTACGains
    nominal: AbstractManipulator

    @property
    def u_max(self):
        return self.gains.u_max

    def virtual_control(self, z1):
        """alpha of eq. (22)-(23), (n,)."""
        g = self.gains
        abar = g.k1 * z1 + g.k2 * sig(z1, g.gamma1) + g.k3 * sig(z1, g.gamma2)  # eq. (23)
        return -quadratic_fraction(z1, abar, g.varpi1)

    def __call__(self, t, q, qd, theta_hat, eta, ref, saturation):
        g = self.gains
        q_d, qd_d, qdd_d = ref
        z1 = q - q_d
        alpha = self.virtual_control(z1)
        z2 = qd - alpha - qd_d - eta  # eq. (20)

        M0 = self.nominal.mass_matrix(q)
        F = self.nominal.solve_mass(M0, -self.nominal.bias(q, qd)) - qdd_d
        Phi = basis(g, jnp.concatenate([q, qd]))
        PhiPhi = jnp.sum(Phi**2)
        vbar = (  # eq. (37); chi = PhiPhi I since every Phi_i is the same Phi(Z)
            g.lambda1 * z2
            + g.lambda2 * sig(z2, g.gamma1)
            + g.lambda3 * sig(z2, g.gamma2)
            + F
            + theta_hat * PhiPhi * z2 / (2 * g.c1**2)
            + eta
        )
        rho = quadratic_fraction(z2, vbar, g.varpi2)  # eq. (36), sign corrected
        v = -self.nominal.mass_times(M0, rho)  # eq. (35)

        if saturation:
            g_v = g.u_max * jnp.tanh(v / g.u_max)  # eq. (3)
            eta_dot = -eta + self.nominal.solve_mass(M0, g_v - v)  # eq. (39)
        else:
            eta_dot = -eta
        theta_hat_dot = (  # eq. (38); sig keeps the power finite if a step leaves theta_hat < 0
            g.c2 * jnp.sum(z2**2) * PhiPhi / (2 * g.c1**2) - g.c3 * theta_hat - g.c4 * sig(theta_hat, g.gamma2)
        )
        return ControlOutput(v=v, theta_hat_dot=theta_hat_dot, eta_dot=eta_dot, z2=z2)
