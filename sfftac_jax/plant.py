"""Manipulator dynamics M(q) qdd + C(q, qd) qd + G(q) = tau (paper eq. 1, 55-57).

Besides its dynamics an arm says what differs between arms elsewhere, so that no caller branches on its
type: the parameters a plant spread scales and how (`box_size`, `scaled`, `scaled_names`: uncertainty.py),
its parameters written out (`parameter_fields`, `parameters`, `parameter_arrays`), its dynamics as CasADi
expressions (`casadi_forward_dynamics`: the optimal-control bound) and an independent implementation of it
(`baseline_twin`: benchmarks). The two-link arm's are here, an arm from a URDF's in robots/urdf_arm.py.
"""

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import trig

PLANT_FIELDS = ("l1", "l2", "m1", "m2", "J1", "J2", "g")
"""The fields of TwoLinkArm, each a leaf with a leading batch axis in a batch of plants."""

SCALED = ("m1", "m2", "J1", "J2")
"""The fields of TwoLinkArm a plant spread scales."""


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
        """M^-1 b for a mass matrix M of this arm: `spd_solve` (a batched LAPACK call per small system dominates
        a vmapped rollout on a CPU). Subclasses may override with a closed form."""
        return spd_solve(M, b)

    def min_mass_eigenvalue(self, M: Float[Array, "n n"]) -> Float[Array, ""]:
        """lambda_min(M), so that ||M^-1||_2 = 1 / lambda_min(M) for the SPD M: `spd_min_eigenvalue` (LAPACK's
        eigvalsh was most of NSFTSMC's vector field on the PUMA 560). Subclasses may override with a closed form."""
        return spd_min_eigenvalue(M)

    def forward_dynamics(
        self, q: Float[Array, " n"], qd: Float[Array, " n"], tau: Float[Array, " n"]
    ) -> Float[Array, " n"]:
        """qdd = M(q)^-1 (tau - C(q, qd) qd - G(q)), (n,) [rad/s^2]."""
        return self.solve_mass(self.mass_matrix(q), tau - self.bias(q, qd))

    def forward_dynamics_scalar(
        self, q: Float[Array, " n"], qd: Float[Array, " n"], tau: Float[Array, " n"]
    ) -> Float[Array, " n"]:
        """`forward_dynamics` written out on scalars where an arm has a closed form (the two-link arm), for the
        digital loop's plant between samples (sfftac_jax.digital); the same numbers."""
        return self.forward_dynamics(q, qd, tau)

    # What differs between arms outside M, C and G (see the module docstring). Not abstract, so that an arm
    # used only for simulation need not provide them; the two arms here provide them all.

    parameter_fields: ClassVar[tuple[str, ...]] = ()
    """The array leaves that make one arm of its kind differ from another (a plant spread perturbs them)."""

    closed_form: ClassVar[bool] = False
    integrates_itself: ClassVar[bool] = False
    """Whether the arm advances itself over a held torque (`hold(disturbance, t, y, u, h)`: the MuJoCo plant,
    sfftac_jax/mujoco_plant.py) instead of the digital loop's RK4 on its forward dynamics."""
    """Whether the dynamics are a closed form of a few dozen operations (the digital loop writes its RK4 stages
    out for such an arm and loops over them otherwise: sfftac_jax/digital.py)."""

    @property
    def n_joints(self) -> int:
        """n, the length of q."""
        raise NotImplementedError(f"{type(self).__name__} does not say its number of joints")

    @property
    def box_size(self) -> int:
        """How many factors `scaled` takes: the parameters a plant spread scales, one factor each."""
        raise NotImplementedError(f"{type(self).__name__} has no plant spread")

    def scaled(self, factors, payload) -> "AbstractManipulator":
        """This arm with its spread parameters times `factors` (box_size,) and a payload [kg] added; on a
        batch (leading axis N on every leaf, factors (N, box_size), payload (N,)) plant by plant."""
        raise NotImplementedError(f"{type(self).__name__} has no plant spread")

    def scaled_names(self) -> list[str]:
        """What `scaled`'s factors scale, in order (written to summaries)."""
        raise NotImplementedError(f"{type(self).__name__} has no plant spread")

    def parameters(self) -> dict:
        """The parameter_fields as plain numbers (JSON-ready): a float, or a list of floats for an array."""
        return {f: np.asarray(getattr(self, f), np.float64).tolist() for f in self.parameter_fields}

    def parameter_arrays(self, prefix: str = "plant_") -> dict[str, np.ndarray]:
        """The parameter_fields as float64 arrays named prefix + field (of a batch: leading axis N)."""
        return {f"{prefix}{f}": np.asarray(getattr(self, f), np.float64) for f in self.parameter_fields}

    def casadi_forward_dynamics(self, ca, q, qd, tau):
        """qdd = M(q)^-1 (tau - C(q, qd) qd - G(q)) as casadi expressions of the symbols q, qd and tau (the
        optimal-control bound's NLP), with this arm's numbers in."""
        raise NotImplementedError(f"{type(self).__name__} has no CasADi dynamics")

    def baseline_twin(self) -> "AbstractManipulator | None":
        """The same arm computed by an independent implementation (the check and the benchmark baseline of
        a faster one), or None where the arm has none."""
        return None


UNROLLED_SOLVE_MAX = 8
"""Largest n for which `spd_solve` writes its Cholesky factorisation out on scalars."""


@jax.custom_jvp
def spd_solve(M: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """M^-1 b for a symmetric positive definite M, by a Cholesky factorisation written out on its scalars.

    For the small mass matrices of an arm, a LAPACK solve is one library call per matrix, which under vmap
    on a CPU costs more than the arithmetic; the factorisation written out (n^3 / 6 multiply-adds, two
    triangular substitutions) becomes a few fused, vectorised loops. Cholesky without pivoting is backward
    stable for SPD matrices, which every mass matrix is. Larger n falls back to `jnp.linalg.solve`.
    Forward mode reuses the factorisation (`_spd_solve_jvp`): dx = M^-1 (db - dM x).
    """
    if M.shape[-1] > UNROLLED_SOLVE_MAX:
        return jnp.linalg.solve(M, b)
    return _substitute(_cholesky(_entries(M)), b)


@spd_solve.defjvp
def _spd_solve_jvp(primals, tangents):
    # One factorisation for the value and every tangent: differentiating through the written-out factorisation
    # would carry each tangent through all of its n^3 / 6 operations (measured slower than LAPACK's JVP).
    M, b = primals
    dM, db = tangents
    n = M.shape[-1]
    if n > UNROLLED_SOLVE_MAX:
        return jax.jvp(jnp.linalg.solve, primals, tangents)  # LAPACK's own JVP, which reuses its factorisation
    factor = _cholesky(_entries(M))
    x = _substitute(factor, b)
    rhs = [db[i] - sum(dM[i, k] * x[k] for k in range(n)) for i in range(n)]  # db - dM x on scalars
    return x, _substitute(factor, rhs)


def _entries(M, shift=None):
    """The scalars of the (n, n) array M - shift I as nested lists, which `_cholesky` takes."""
    n = M.shape[-1]
    return [[M[i, j] - shift if i == j and shift is not None else M[i, j] for j in range(n)] for i in range(n)]


def _cholesky(M):
    """(L as nested lists of scalars, 1 / diag(L)) with M = L L^T, for M as nested lists of scalars."""
    n = len(M)
    L = [[None] * n for _ in range(n)]
    inv_diag = [None] * n
    for j in range(n):
        d = jnp.sqrt(M[j][j] - sum((L[j][k] ** 2 for k in range(j)), 0.0))
        inv_diag[j] = 1.0 / d
        for i in range(j + 1, n):
            L[i][j] = (M[i][j] - sum((L[i][k] * L[j][k] for k in range(j)), 0.0)) * inv_diag[j]
    return L, inv_diag


def _substitute(factor, b):
    """x with L L^T x = b, from `_cholesky`'s factor."""
    L, inv_diag = factor
    n = len(inv_diag)
    y = [None] * n
    for i in range(n):  # L y = b
        y[i] = (b[i] - sum((L[i][k] * y[k] for k in range(i)), 0.0)) * inv_diag[i]
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), 0.0)) * inv_diag[i]
    return jnp.stack(x)


LAGUERRE_MAX_ITERATIONS = 100
"""Cap on `spd_min_eigenvalue`'s iterations (PUMA 560 mass matrices take 7; a triple lowest eigenvalue ~40)."""


@jax.custom_jvp
def spd_min_eigenvalue(M: Float[Array, "n n"]) -> Float[Array, ""]:
    """lambda_min(M) for a symmetric positive definite M, by Laguerre's iteration on p(x) = det(M - x I).

    p has only real roots, and from any x below the smallest one Laguerre's step moves x up without passing
    it, cubically near a simple root, linearly near a multiple one (exactly in one step if all n are equal).
    Each step needs tr((M - x I)^-1) and tr((M - x I)^-2), read off the Cholesky factor L of M - x I as
    ||L^-1||_F^2 and ||L^-T L^-1||_F^2, written out on the scalars as `spd_solve` is (about 150 multiply-adds);
    under vmap LAPACK's eigvalsh cost 3.5 us per PUMA 560 mass matrix, this loop 0.4-0.8 us (benchmarks/RESULTS.md,
    section 7). It starts at 0 and stops when a step no longer shrinks (at round-off) or falls below
    4 ulp of x, or when M - x I is no longer numerically positive definite (x at lambda_min to round-off): so
    the result does not hang on a sweep count that suits one arm. Larger n falls back to eigvalsh.
    """
    n = M.shape[-1]
    if n > UNROLLED_SOLVE_MAX:
        return jnp.linalg.eigvalsh(M)[0]
    eps = jnp.finfo(M.dtype).eps

    def laguerre_step(x):
        L, inv_diag = _cholesky(_entries(M, x))
        X = [[None] * n for _ in range(n)]  # L^-1, lower triangular
        for j in range(n):
            X[j][j] = inv_diag[j]
            for i in range(j + 1, n):
                X[i][j] = -sum((L[i][k] * X[k][j] for k in range(j, i)), 0.0) * inv_diag[i]
        tr_inv = sum((X[i][j] ** 2 for i in range(n) for j in range(i + 1)), 0.0)
        tr_inv2 = 0.0  # ||X^T X||_F^2, over the upper triangle of the symmetric X^T X
        for a in range(n):
            for b in range(a, n):
                v = sum((X[i][a] * X[i][b] for i in range(b, n)), 0.0)
                tr_inv2 = tr_inv2 + (1.0 if a == b else 2.0) * v * v
        step = n / (tr_inv + jnp.sqrt((n - 1) * jnp.maximum(n * tr_inv2 - tr_inv**2, 0.0)))
        return jnp.where(jnp.isfinite(step) & (step > 0), step, 0.0)  # 0: M - x I not positive definite

    def go_on(carry):
        x, step, previous, k = carry
        return (step > 4 * eps * x) & (step < previous) & (k < LAGUERRE_MAX_ITERATIONS)

    def body(carry):
        x, step, _, k = carry
        x = x + step
        return x, laguerre_step(x), step, k + 1

    zero = jnp.zeros((), M.dtype)
    x, step, _, _ = jax.lax.while_loop(go_on, body, (zero, laguerre_step(zero), jnp.array(jnp.inf, M.dtype), 0))
    return x + step  # the last step taken is below round-off, or 0


@spd_min_eigenvalue.defjvp
def _spd_min_eigenvalue_jvp(primals, tangents):
    # d lambda = v^T dM v for the unit eigenvector v of a simple lambda_min (as eigh's rule), v by three steps of
    # inverse iteration with M - (lambda - delta) I, a shift delta = 1e-10 tr(M) / n far above round-off, so
    # that the factorisation stays positive definite, and far below the gap to lambda_2 on a mass matrix.
    (M,), (dM,) = primals, tangents
    n = M.shape[-1]
    if n > UNROLLED_SOLVE_MAX:
        return jax.jvp(lambda A: jnp.linalg.eigvalsh(A)[0], primals, tangents)
    lam = spd_min_eigenvalue(M)
    shift = lam - 1e-10 * jnp.trace(M) / n
    factor = _cholesky(_entries(M, shift))
    v = jnp.ones(n, M.dtype)
    for _ in range(3):
        v = _substitute(factor, v)
        v = v / jnp.linalg.norm(v)
    return lam, v @ dM @ v


def _cramer(M, b):
    """M^-1 b for a 2x2 M by Cramer's rule (linear in b, so the JVP rule below applies it to tangents too)."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    return jnp.array([M[1, 1] * b[0] - M[0, 1] * b[1], M[0, 0] * b[1] - M[1, 0] * b[0]]) / det


_cramer_solve = jax.custom_jvp(_cramer)


@_cramer_solve.defjvp
def _cramer_solve_jvp(primals, tangents):
    # dx = M^-1 (db - dM x) by the same rule: autodiff of the quotient keeps more intermediate results as
    # buffers of their own (an XLA kernel each on a CPU; the digital tuner's gradient measured slower).
    M, b = primals
    dM, db = tangents
    x = _cramer(M, b)
    return x, _cramer(M, [db[i] - dM[i, 0] * x[0] - dM[i, 1] * x[1] for i in range(2)])


def casadi_mass_matrix(ca, p: dict[str, float], q):
    """M(q) of TwoLinkArm (eq. 55) as a 2x2 casadi expression, p its `parameters()`."""
    c2 = ca.cos(q[1])
    m12 = p["m2"] * p["l2"] ** 2 + p["m2"] * p["l1"] * p["l2"] * c2
    m11 = (p["m1"] + p["m2"]) * p["l1"] ** 2 + p["m2"] * p["l2"] ** 2 + 2 * p["m2"] * p["l1"] * p["l2"] * c2 + p["J1"]
    m22 = p["m2"] * p["l2"] ** 2 + p["J2"]
    return ca.vertcat(ca.horzcat(m11, m12), ca.horzcat(m12, m22))


def casadi_bias(ca, p: dict[str, float], q, qd):
    """C(q, qd) qd + G(q) of TwoLinkArm (eq. 56-57) as a (2,) casadi expression, p its `parameters()`."""
    h = p["m2"] * p["l1"] * p["l2"] * ca.sin(q[1])
    g2 = p["m2"] * p["l2"] * p["g"] * ca.cos(q[0] + q[1])
    g1 = (p["m1"] + p["m2"]) * p["l1"] * p["g"] * ca.cos(q[0]) + g2
    return ca.vertcat(-h * qd[1] * qd[0] - h * (qd[0] + qd[1]) * qd[1] + g1, h * qd[0] * qd[0] + g2)


class TwoLinkArm(AbstractManipulator):
    """The paper's planar two-link arm (eq. 55-57); defaults are the true parameters.

    q is measured from the horizontal (gravity enters through cos q1, cos(q1 + q2)). A plant spread scales
    m1, m2, J1, J2 and adds its payload to m2 (a point mass at the tip of link 2, so a payload there adds to m2
    exactly); lengths and g are kept.
    """

    parameter_fields: ClassVar[tuple[str, ...]] = PLANT_FIELDS
    closed_form: ClassVar[bool] = True

    l1: float = 1.0
    l2: float = 0.8
    m1: float = 1.5
    m2: float = 0.5
    J1: float = 5.0
    J2: float = 5.0
    g: float = 9.8

    def mass_matrix(self, q):
        c2 = trig.cos(q[1])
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
        h = self.m2 * self.l1 * self.l2 * trig.sin(q[1])
        return jnp.array([[-h * qd[1], -h * (qd[0] + qd[1])], [h * qd[0], 0.0 * h]])

    def gravity(self, q):
        g2 = self.m2 * self.l2 * self.g * trig.cos(q[0] + q[1])
        g1 = (self.m1 + self.m2) * self.l1 * self.g * trig.cos(q[0]) + g2
        return jnp.array([g1, g2])

    def bias(self, q, qd):
        # C qd written out: a 2x2 matrix-vector product is a separate (slow) dot kernel per call in XLA on a CPU.
        h = self.m2 * self.l1 * self.l2 * trig.sin(q[1])
        cqd = jnp.array([-h * qd[1] * qd[0] - h * (qd[0] + qd[1]) * qd[1], h * qd[0] * qd[0]])
        return cqd + self.gravity(q)

    def forward_dynamics_scalar(self, q, qd, tau):
        # mass_matrix, bias and solve_mass's terms and Cramer's rule, in their order, without the small arrays they
        # stack (M, C qd + G): each stack is an XLA kernel of its own on a CPU, and the RK4 substeps of the digital
        # loop call this 8 times a sample (+22 % rollouts/s there; the same numbers to 1e-14, bit for bit on the paper's
        # plant, not always on sampled plants, whose parameters XLA combines in another order). Not used in the
        # continuous loop's vector field, where XLA shares these terms with the controller's and the stacked form
        # measured faster (STIFF 29.6 against 25.2 rollouts/s).
        c2 = trig.cos(q[1])
        m12 = self.m2 * self.l2**2 + self.m2 * self.l1 * self.l2 * c2
        m11 = (self.m1 + self.m2) * self.l1**2 + self.m2 * self.l2**2 + 2 * self.m2 * self.l1 * self.l2 * c2 + self.J1
        m22 = self.m2 * self.l2**2 + self.J2
        h = self.m2 * self.l1 * self.l2 * trig.sin(q[1])
        g2 = self.m2 * self.l2 * self.g * trig.cos(q[0] + q[1])
        g1 = (self.m1 + self.m2) * self.l1 * self.g * trig.cos(q[0]) + g2
        b0 = tau[0] - (-h * qd[1] * qd[0] - h * (qd[0] + qd[1]) * qd[1] + g1)
        b1 = tau[1] - (h * qd[0] * qd[0] + g2)
        det = m11 * m22 - m12 * m12
        return jnp.stack([m22 * b0 - m12 * b1, m11 * b1 - m12 * b0]) / det

    def mass_times(self, M, x):
        return jnp.array([M[0, 0] * x[0] + M[0, 1] * x[1], M[1, 0] * x[0] + M[1, 1] * x[1]])

    def solve_mass(self, M, b):
        return _cramer_solve(M, b)

    def min_mass_eigenvalue(self, M):
        # Smaller root of the characteristic polynomial of the symmetric 2x2 M.
        half_tr = 0.5 * (M[0, 0] + M[1, 1])
        return half_tr - jnp.sqrt((0.5 * (M[0, 0] - M[1, 1])) ** 2 + M[0, 1] ** 2)

    def potential_energy(self, q: Float[Array, " n"]) -> Float[Array, ""]:
        """P(q) with G = dP/dq, for the energy-conservation check."""
        return (self.m1 + self.m2) * self.l1 * self.g * trig.sin(q[0]) + self.m2 * self.l2 * self.g * trig.sin(
            q[0] + q[1]
        )

    @property
    def n_joints(self) -> int:
        return 2

    @property
    def box_size(self) -> int:
        return len(SCALED)

    def scaled(self, factors, payload) -> "TwoLinkArm":
        values = {f: getattr(self, f) for f in PLANT_FIELDS}
        for j, f in enumerate(SCALED):
            values[f] = values[f] * factors[..., j]
        values["m2"] = values["m2"] + payload
        return TwoLinkArm(**values)

    def scaled_names(self) -> list[str]:
        return list(SCALED)

    def casadi_forward_dynamics(self, ca, q, qd, tau):
        # The closed form of eq. 55-57, its 2x2 solve by Cramer's rule (as solve_mass).
        p = self.parameters()
        M = casadi_mass_matrix(ca, p, q)
        b = tau - casadi_bias(ca, p, q, qd)
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        return ca.vertcat(M[1, 1] * b[0] - M[0, 1] * b[1], M[0, 0] * b[1] - M[1, 0] * b[0]) / det


def paper_true_arm() -> TwoLinkArm:
    """The true plant of Section IV: m1 = 1.5 kg, m2 = 0.5 kg."""
    return TwoLinkArm()


def paper_nominal_arm() -> TwoLinkArm:
    """The model the controller knows, M0, C0, G0: m1 = 1.2 kg, m2 = 0.4 kg."""
    return TwoLinkArm(m1=1.2, m2=0.4)
