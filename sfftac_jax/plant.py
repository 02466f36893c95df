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

    def bias(self, q: Float[Array, " n"], qd: Float[Array, " n"]) -> Float[Array, " n"]:
        """C(q, qd) qd + G(q), (n,) [N m]. Subclasses may override with a closed form."""
        return self.coriolis(q, qd) @ qd + self.gravity(q)

    def mass_times(self, M: Float[Array, "n n"], x: Float[Array, " n"]) -> Float[Array, " n"]:
        """M x for a mass matrix M of this arm. Subclasses may override with a closed form."""
        return M @ x

    def solve_mass(self, M: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
        """M^-1 b for a mass matrix M of this arm. Subclasses may override with a closed form
        (a batched LAPACK call per 2x2 system dominates a vmapped rollout on a CPU)."""
        return jnp.linalg.solve(M, b)

    def min_mass_eigenvalue(self, M: Float[Array, "n n"]) -> Float[Array, ""]:
        """lambda_min(M), so that ||M^-1||_2 = 1 / lambda_min(M) for the SPD M."""
        return jnp.linalg.eigvalsh(M)[0]

    def forward_dynamics(
        self, q: Float[Array, " n"], qd: Float[Array, " n"], tau: Float[Array, " n"]
    ) -> Float[Array, " n"]:
        """qdd = M(q)^-1 (tau - C(q, qd) qd - G(q)), (n,) [rad/s^2]."""
        return self.solve_mass(self.mass_matrix(q), tau - self.bias(q, qd))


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

    def bias(self, q, qd):
        # C qd written out: a 2x2 matrix-vector product is a separate (slow) dot kernel per call in XLA on a CPU.
        h = self.m2 * self.l1 * self.l2 * jnp.sin(q[1])
        cqd = jnp.array([-h * qd[1] * qd[0] - h * (qd[0] + qd[1]) * qd[1], h * qd[0] * qd[0]])
        return cqd + self.gravity(q)

    def mass_times(self, M, x):
        return jnp.array([M[0, 0] * x[0] + M[0, 1] * x[1], M[1, 0] * x[0] + M[1, 1] * x[1]])

    def solve_mass(self, M, b):
        # Cramer's rule for the 2x2 system.
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        return jnp.array([M[1, 1] * b[0] - M[0, 1] * b[1], M[0, 0] * b[1] - M[1, 0] * b[0]]) / det

    def min_mass_eigenvalue(self, M):
        # Smaller root of the characteristic polynomial of the symmetric 2x2 M.
        half_tr = 0.5 * (M[0, 0] + M[1, 1])
        return half_tr - jnp.sqrt((0.5 * (M[0, 0] - M[1, 1])) ** 2 + M[0, 1] ** 2)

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
