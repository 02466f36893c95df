"""SFFTAC: singularity-free fixed-time neuro-adaptive control (eq. 21-23, 34-39).

Signs follow docs/equations.md, which corrects the paper's typos from its own Lyapunov proof:
alpha's numerator is abar^2 z1 (eq. 22), F carries -C0 qd (eq. 32), and rho has no leading
minus (eq. 36), so that -z2^T rho <= -z2^T vbar + n varpi2 (Lemma 2) as eq. (40) needs.
"""

import functools
import math

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from ..gains import ADMISSIBLE, SFFTACGains, check_admissible
from ..plant import AbstractManipulator
from ..sig import sig
from .base import AbstractController, ControlOutput


@jax.custom_jvp
def quadratic_fraction(x, xbar, varpi):
    """xbar^2 x / sqrt(x^2 xbar^2 + varpi^2): the singularity-free form of eq. (22) and (36).

    Behaves like |xbar| sgn(x) outside a layer |x xbar| < varpi and like (xbar^2 / varpi) x inside.
    Written with one reciprocal square root r (XLA rewrites the quotient by a square root that way on its
    own), and differentiated from the same r: with D = x^2 xbar^2 + varpi^2,
    d/dx = xbar^2 varpi^2 r^3, d/dxbar = x xbar r (1 + varpi^2 r^2), d/dvarpi = -xbar^2 x varpi r^3.
    """
    return xbar**2 * x * jax.lax.rsqrt(x**2 * xbar**2 + varpi**2)


@functools.partial(quadratic_fraction.defjvp, symbolic_zeros=True)
def _quadratic_fraction_jvp(primals, tangents):
    # The derivative from the value's own r: autodiff of the quotient keeps more intermediate results as
    # buffers of their own (an XLA kernel each on a CPU), and the digital tuner's gradient measured slower.
    x, xbar, varpi = primals
    dx, dxbar, dvarpi = tangents
    r = jax.lax.rsqrt(x**2 * xbar**2 + varpi**2)
    out = xbar**2 * x * r
    r3 = r**3
    d = jnp.zeros_like(out)
    if not isinstance(dx, SymbolicZero):
        d = d + (xbar**2 * varpi**2 * r3) * dx
    if not isinstance(dxbar, SymbolicZero):
        d = d + (x * xbar * r * (1.0 + varpi**2 * r**2)) * dxbar
    if not isinstance(dvarpi, SymbolicZero):
        d = d - (xbar**2 * x * varpi * r3) * dvarpi
    return out, d


def basis(gains: SFFTACGains, Z):
    """Sigmoid basis Phi(Z) = s1 / (s2 + exp(-Z / s3)) + s4 of eq. (34), elementwise over Z = [q; qd]."""
    return gains.sigma1 / (gains.sigma2 + jnp.exp(-Z / gains.sigma3)) + gains.sigma4


class SFFTAC(AbstractController):
    """The paper's controller; its own state is s = [theta_hat (1), eta (n)], the adaptive law's estimate
    (eq. 38) and the auxiliary system (eq. 39)."""

    params: SFFTACGains
    nominal: AbstractManipulator

    name = "sfftac"
    label = "SFFTAC"
    params_class = SFFTACGains
    admissible = ADMISSIBLE
    # varpi1 is held: it sets the steady-state error directly (tuning/params.py).
    tunable = ("k1", "k2", "k3", "lambda1", "lambda2", "lambda3", "gamma1", "gamma2", "c1", "c2", "c3", "c4",
               "varpi2")
    certified = True

    @property
    def gains(self) -> SFFTACGains:
        return self.params

    def state_size(self, n):
        return n + 1

    @classmethod
    def check(cls, params):
        return check_admissible(params)  # the ranges and the float64 conditions of the certificate

    def adaptive_signals(self, s, n):
        return s[0], s[1:]

    def sampled_update(self, s, state_dot, ts, exact):
        if not exact:
            return s + ts * state_dot
        # eta' = -eta + b (eq. 39) exactly over the sample, b = eta_dot + eta held; theta_hat by Euler on its drive.
        decay = math.exp(-ts)
        theta_hat = s[0] + ts * state_dot[0]
        eta = decay * s[1:] + (1.0 - decay) * (state_dot[1:] + s[1:])
        return jnp.concatenate([theta_hat[None], eta])

    def virtual_control(self, z1):
        """alpha of eq. (22)-(23), (n,)."""
        g = self.gains
        abar = g.k1 * z1 + g.k2 * sig(z1, g.gamma1) + g.k3 * sig(z1, g.gamma2)  # eq. (23)
        return -quadratic_fraction(z1, abar, g.varpi1)

    def __call__(self, t, q, qd, s, ref, saturation):
        g = self.gains
        theta_hat, eta = s[0], s[1:]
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
        return ControlOutput(v=v, state_dot=jnp.concatenate([theta_hat_dot[None], eta_dot]), z2=z2)
