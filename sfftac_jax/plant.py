"""Manipulator dynamics M(q) qdd + C(q, qd) qd + G(q) = tau (paper eq. 1, 55-57)."""

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class AbstractManipulator(eqx.Module):
    """An n-joint rigid arm. Subclasses provide M, C and G; the rest follows."""

    @abc.abstractmethod
    def mass_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n n"]:
        """M(q): (n, n) symmetric positive definite inertia matrix [kg m^2]."""

    @abc.abstractmethod
    def coriolis(self, q: Float[Array, " n"], qd: Float[Array, " n"]) -> Float[Array, "n n"]:
        """C(q, qd): (n, n) Coriolis/centripetal matrix, with Mdot - 2C skew-symmetric."""

    @abc.abstractmethod
    def gravity(self, q: Float[Array, " n"]) -> Float[Array, " n"]:
        """G(q): (n,) gravity torques [N m]."""

    def forward_dynamics(
        self, q: Float[Array, " n"], qd: Float[Array, " n"], tau: Float[Array, " n"]
    ) -> Float[Array, " n"]:
        """qdd = M(q)^-1 (tau - C(q, qd) qd - G(q)), (n,) [rad/s^2]."""
        rhs = tau - self.coriolis(q, qd) @ qd - self.gravity(q)
        return jnp.linalg.solve(self.mass_matrix(q), rhs)


class TwoLinkArm(AbstractManipulator):
    """The paper's planar two-link arm (eq. 55-57); defaults are the true parameters.

    q is measured from the horizontal (gravity enters through cos q1, cos(q1 + q2)).
    """

    l1: float = 1.0
    l2: float = 0.8
    m1: float = 1.5
    m2: float = 0.5
    J1: float = 5.0
    J2: float = 5.0
    g: float = 9.8

    def mass_matrix(self, q):
        c2 = jnp.cos(q[1])
        m12 = self.m2 * self.l2**2 + self.m2 * self.l1 * self.l2 * c2
        m11 = (
            (self.m1 + self.m2) * self.l1**2
            + self.m2 * self.l2**2
            + 2 * self.m2 * self.l1 * self.l2 * c2
            + self.J1
        )
        m22 = self.m2 * self.l2**2 + self.J2
        return jnp.array([[m11, m12], [m12, m22]])

    def coriolis(self, q, qd):
        h = self.m2 * self.l1 * self.l2 * jnp.sin(q[1])
        return jnp.array([[-h * qd[1], -h * (qd[0] + qd[1])], [h * qd[0], 0.0 * h]])

    def gravity(self, q):
        g2 = self.m2 * self.l2 * self.g * jnp.cos(q[0] + q[1])
        g1 = (self.m1 + self.m2) * self.l1 * self.g * jnp.cos(q[0]) + g2
        return jnp.array([g1, g2])

    def potential_energy(self, q: Float[Array, " n"]) -> Float[Array, ""]:
        """P(q) with G = dP/dq, for the energy-conservation check."""
        return (self.m1 + self.m2) * self.l1 * self.g * jnp.sin(q[0]) + self.m2 * self.l2 * self.g * jnp.sin(
            q[0] + q[1]
        )


def paper_true_arm() -> TwoLinkArm:
    """The true plant of Section IV: m1 = 1.5 kg, m2 = 0.5 kg."""
    return TwoLinkArm()


def paper_nominal_arm() -> TwoLinkArm:
    """The model the controller knows, M0, C0, G0: m1 = 1.2 kg, m2 = 0.4 kg."""
    return TwoLinkArm(m1=1.2, m2=0.4)
