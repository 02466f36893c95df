"""Rosenbrock methods for diffrax: linearly implicit, L-stable, with the exact Jacobian from `jax.jacfwd`.

Why: the boundary layer of rho (varpi2 = 1e-3) gives the closed loop a fast mode, about
-vbar^2 / varpi2, that caps an explicit step by stability, not by accuracy (benchmarks/RESULTS.md).
An L-stable method takes that mode implicitly. A Rosenbrock method does so without Newton
iterations: each step solves s linear systems with one matrix, I / (h gamma) - J, where
J = df/dy at the step's start. For the 7-state loop J costs one forward-mode pass with 8
tangents (7 for y and 1 for t, since the loop is non-autonomous) and the matrix is 7 x 7 (5 x 5 with the
loop's dq/dt = qd rows eliminated, `AbstractRosenbrock.kinematic`).

Form of the step (Hairer & Wanner, Solving ODEs II, sec. IV.7, the transformed variables of
their RODAS code): for stages i = 1..s,

    (I / (h gamma) - J) k_i = f(t0 + c_i h, y0 + sum_{j<i} a_ij k_j) + h d_i df/dt + sum_{j<i} (C_ij / h) k_j,

and y1 = y0 + sum_i m_i k_i, error estimate sum_i e_i k_i. Every coefficient is a field of
`RosenbrockTableau`; the methods are final subclasses of `AbstractRosenbrock`.

The closed loop is not smooth everywhere (the clip of the saturation, sig^p near 0). A Rosenbrock
method assumes a smooth f; its error estimate rejects the steps that straddle a kink, and
tests/test_rosenbrock.py checks the loop against the DOP853 reference.

Forward-mode differentiable (diffrax.ForwardMode, jax.jacfwd through the solve): the step is
ordinary JAX code, including the matrix inverse.
"""

from collections.abc import Callable
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from diffrax import AbstractTerm
from jax.flatten_util import ravel_pytree


class RosenbrockTableau(eqx.Module):
    """Coefficients of an s-stage Rosenbrock method in the transformed form of the module docstring.

    a, C (s, s) strictly lower triangular; c, d, m, e (s,); gamma the diagonal. The dense output is
    y(theta) = (1 - theta) y0 + theta (y1 + (1 - theta) (K1 + theta (K2 + theta (K3 + ...)))) with
    K = H @ k, H (r, s).
    """

    gamma: float
    a: np.ndarray
    C: np.ndarray
    c: np.ndarray
    d: np.ndarray
    m: np.ndarray
    e: np.ndarray
    H: np.ndarray

    def __check_init__(self):
        s = len(self.c)
        for name in ("a", "C"):
            M = getattr(self, name)
            if M.shape != (s, s) or np.any(np.triu(M) != 0):
                raise ValueError(f"{name} must be strictly lower triangular, ({s}, {s})")
        if not all(getattr(self, k).shape == (s,) for k in ("d", "m", "e")) or self.H.ndim != 2 or self.H.shape[1] != s:
            raise ValueError("d, m, e must have shape (s,) and H shape (r, s)")


def _stiffly_accurate(gamma, a_rows, C_rows, c, d, H) -> RosenbrockTableau:
    """A RODAS-type tableau from the published rows: stage p (the last of `a_rows`) starts at t0 + h,
    every later stage adds the previous increment, y1 adds the last one, and the error estimate is
    the last increment. a_rows: stages 2..p; C_rows: stages 2..s; c: c_2..c_(p-1); d: d_1..d_(p-1)."""
    s = len(C_rows) + 1
    p = len(a_rows) + 1
    a = np.zeros((s + 1, s))  # row s: the weights m of y1
    C = np.zeros((s, s))
    for i, row in enumerate(a_rows, start=1):
        a[i, : len(row)] = row
    for i in range(p, s + 1):
        a[i, : i - 1] = a[i - 1, : i - 1]
        a[i, i - 1] = 1.0
    for i, row in enumerate(C_rows, start=1):
        C[i, : len(row)] = row
    e = np.zeros(s)
    e[-1] = 1.0
    c = np.concatenate([[0.0], c, np.ones(s - p + 1)])
    d = np.concatenate([d, np.zeros(s - len(d))])
    return RosenbrockTableau(gamma=gamma, a=a[:s], C=C, c=c, d=d, m=a[s], e=e, H=np.array(H, dtype=float))


# Hairer & Wanner's RODAS (order 4(3), L-stable, stiffly accurate): the coefficients of their Fortran
# code RODAS (METH = 1), with its third-order dense output.
_RODAS4 = _stiffly_accurate(
    gamma=0.25,
    a_rows=[
        [1.544000000000000],
        [0.9466785280815826, 0.2557011698983284],
        [3.314825187068521, 2.896124015972201, 0.9986419139977817],
        [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950],
    ],
    C_rows=[
        [-5.668800000000000],
        [-2.430093356833875, -0.2063599157091915],
        [-0.1073529058151375, -9.594562251023355, -20.47028614809616],
        [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160],
        [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054],
    ],
    c=[0.386, 0.21, 0.63],
    d=[0.25, -0.1043, 0.1035, -0.03620000000000023],
    H=[
        [10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823, 1.025137723295662, 0.0],
        [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386, -6.594389125716872, 0.0],
    ],
)

# Steinebach's Rodas5P (2023; order 5(4), L-stable, stiffly accurate, 8 stages), with its
# fourth-order dense output.
_RODAS5P = _stiffly_accurate(
    gamma=0.21193756319429014,
    a_rows=[
        [3.0],
        [2.849394379747939, 0.45842242204463923],
        [-6.954028509809101, 2.489845061869568, -10.358996098473584],
        [2.8029986275628964, 0.5072464736228206, -0.3988312541770524, -0.04721187230404641],
        [-7.502846399306121, 2.561846144803919, -11.627539656261098, -0.18268767659942256, 0.030198172008377946],
    ],
    C_rows=[
        [-14.155112264123755],
        [-17.97296035885952, -2.859693295451294],
        [147.12150275711716, -1.41221402718213, 71.68940251302358],
        [165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306],
        [24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125, -0.6610691825249471],
        [30.91273214028599, -3.1208243349937974, 77.79954646070892, 34.28646028294783, -19.097331116725623,
         -28.087943162872662],
        [37.80277123390563, -3.2571969029072276, 112.26918849496327, 66.9347231244047, -40.06618937091002,
         -54.66780262877968, -9.48861652309627],
    ],
    c=[0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664],
    d=[0.21193756319429014, -0.42387512638858027, -0.3384627126235924, 1.8046452872882734, 2.325825639765069],
    H=[
        [25.948786856663858, -2.5579724845846235, 10.433815404888879, -2.3679251022685204, 0.524948541321073,
         1.1241088310450404, 0.4272876194431874, -0.17202221070155493],
        [-9.91568850695171, -0.9689944594115154, 3.0438037242978453, -24.495224566215796, 20.176138334709044,
         15.98066361424651, -6.789040303419874, -6.710236069923372],
        [11.419903575922262, 2.8879645146136994, 72.92137995996029, 80.12511834622643, -52.072871366152654,
         -59.78993625266729, -0.15582684282751913, 4.883087185713722],
    ],
)


def inverse(A: jax.Array) -> jax.Array:
    """A^-1 of a small square matrix by Gauss-Jordan elimination with partial pivoting, unrolled.

    Why not LAPACK (jax.scipy.linalg.lu_factor / lu_solve): for a 7 x 7 matrix per lane the custom
    calls cost more than the arithmetic; unrolled, XLA fuses the elimination, and a Rosenbrock step
    of the closed loop ran 1.8x faster over 32 vmapped lanes (benchmarks/RESULTS.md). A singular A
    gives non-finite entries, which the step's error estimate turns into a rejected step.
    """
    n = A.shape[0]
    M = jnp.concatenate([A, jnp.eye(n, dtype=A.dtype)], axis=1)
    rows = jnp.arange(n)
    for k in range(n):
        p = jnp.argmax(jnp.where(rows >= k, jnp.abs(M[:, k]), -1.0))
        row_k, row_p = M[k], M[p]
        M = M.at[p].set(row_k).at[k].set(row_p)
        pivot_row = M[k] / M[k, k]
        M = (M - M[:, k : k + 1] * pivot_row[None, :]).at[k].set(pivot_row)
    return M[:, n:]


class RosenbrockInterpolation(diffrax.AbstractLocalInterpolation):
    """The dense output of a Rosenbrock step: y0, y1 and the combinations K = H @ k of its stages."""

    t0: float
    t1: float
    y0: object
    y1: object
    k: object  # y's pytree with a leading axis of r (rows of H) on every leaf

    def evaluate(self, t0, t1=None, left: bool = True):
        del left
        if t1 is not None:
            return self.evaluate(t1) - self.evaluate(t0)
        theta = (t0 - self.t0) / (self.t1 - self.t0)
        def horner(y0, y1, k):
            inner = k[-1]
            for r in range(k.shape[0] - 2, -1, -1):
                inner = k[r] + theta * inner
            return (1 - theta) * y0 + theta * (y1 + (1 - theta) * inner)

        return jax.tree.map(horner, self.y0, self.y1, self.k)


class AbstractRosenbrock(diffrax.AbstractAdaptiveSolver):
    """A Rosenbrock method for an ODETerm whose state is one array (or a pytree, flattened inside).

    The Jacobian and df/dt are recomputed at the start of every step, exactly, by forward mode;
    the matrix I / (h gamma) - J is inverted once per step (`inverse`).

    `kinematic = p` declares that the first p states are positions whose derivative is exactly the next p
    (a mechanical system's dq/dt = qd: every closed loop here, `SolverConfig.solver_for`). The first p rows
    of J are then [0 I 0], and each stage's system (a I - J) k = b, a = 1 / (h gamma), reduces to the other
    rows: (a I - J_rr - J_rq E / a) k_r = b_r + J_rq b_q / a, with E k_r the velocity part of k_r, and
    k_q = (b_q + E k_r) / a. The inverse is then of n - p rows instead of n (5 x 5 for the two-link SFFTAC
    loop, 13 x 13 for the PUMA 560's), the same k to round-off. A step whose J does not have those rows
    fails (diffrax.RESULTS.singular), so a wrong declaration cannot pass silently.
    """

    tableau: eqx.AbstractClassVar[RosenbrockTableau]
    kinematic: int = eqx.field(static=True, default=0)
    term_structure: ClassVar = AbstractTerm
    interpolation_cls: ClassVar[Callable[..., RosenbrockInterpolation]] = RosenbrockInterpolation

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        tab = self.tableau
        y0_flat, unravel = ravel_pytree(y0)
        n = y0_flat.shape[0]
        h = t1 - t0

        def f(t, y):
            return ravel_pytree(terms.vf(t, unravel(y), args))[0]

        def f_ty(ty):
            return f(ty[0], ty[1:])

        # One forward pass with n + 1 tangents: df/dt, J = df/dy, and f(t0, y0) as the primal.
        ty0 = jnp.concatenate([jnp.asarray(t0, y0_flat.dtype)[None], y0_flat])
        f0, jac = jax.vmap(lambda v: jax.jvp(f_ty, (ty0,), (v,)), out_axes=(None, 1))(jnp.eye(n + 1, dtype=ty0.dtype))
        f_t, J = jac[:, 0], jac[:, 1:]
        solve, structured = self._linear_solver(J, 1.0 / (h * tab.gamma))

        ks = self._stages(f, t0, h, y0_flat, f0, f_t, solve)
        y1 = y0_flat + sum(tab.m[j] * ks[j] for j in range(len(ks)) if tab.m[j] != 0)
        y_err = sum(tab.e[j] * ks[j] for j in range(len(ks)) if tab.e[j] != 0)
        K = jnp.stack([sum(tab.H[r, j] * ks[j] for j in range(len(ks)) if tab.H[r, j] != 0) for r in range(len(tab.H))])
        finite = jnp.all(jnp.isfinite(y1)) & structured
        result = diffrax.RESULTS.where(finite, diffrax.RESULTS.successful, diffrax.RESULTS.singular)
        dense_info = dict(y0=y0, y1=unravel(y1), k=jax.vmap(unravel)(K))
        return unravel(y1), unravel(y_err), dense_info, None, result

    def _stages(self, f, t0, h, y0_flat, f0, f_t, solve):
        """The s stage increments k_i, stages 2..s in one loop.

        Why a loop: unrolled, every stage inlined its own copy of the vector field (7 for Rodas5P, besides the
        Jacobian's), and XLA compiled each; looped it compiles one. STIFF's compile fell from 8.8-9.2 to
        5.6-6.7 s at the same throughput or 3 % more (benchmarks/RESULTS.md, section 0). The products with a's
        and C's rows cost s multiply-adds per state where the unrolled sums skipped the zeros: nothing next to
        a vector field. It changes the last bits of every step, so STIFF was validated again with it.
        """
        tab = self.tableau
        s, n = len(tab.c), y0_flat.shape[0]
        dtype = y0_flat.dtype
        a, C = jnp.asarray(tab.a, dtype), jnp.asarray(tab.C, dtype)
        c, d = jnp.asarray(tab.c, dtype), jnp.asarray(tab.d, dtype)

        def weighted(w, ks):
            return jnp.sum(w[:, None] * ks, axis=0)  # a (s,) x (s, n) product XLA fuses

        def stage(i, ks):
            fi = f(t0 + c[i] * h, y0_flat + weighted(a[i], ks))
            return ks.at[i].set(solve(fi + (h * d[i]) * f_t + weighted(C[i], ks) / h))

        ks = jnp.zeros((s, n), dtype).at[0].set(solve(f0 + (h * tab.d[0]) * f_t))
        ks = jax.lax.fori_loop(1, s, stage, ks)
        return [ks[i] for i in range(s)]

    def _linear_solver(self, J, a):
        """(b -> (a I - J)^-1 b, whether J has the declared kinematic rows), one inverse for every stage."""
        n, p = J.shape[0], self.kinematic

        def matvec(A, x):
            return jnp.sum(A * x[None, :], axis=1)  # a matvec XLA fuses, unlike a dot on a CPU

        if p == 0:
            W_inv = inverse(a * jnp.eye(n, dtype=J.dtype) - J)
            return (lambda b: matvec(W_inv, b)), jnp.array(True)
        kinematic_rows = jnp.zeros((p, n), J.dtype).at[:, p : 2 * p].set(jnp.eye(p, dtype=J.dtype))
        structured = jnp.all(J[:p] == kinematic_rows)
        J_rq, J_rr = J[p:, :p], J[p:, p:]
        W_inv = inverse((a * jnp.eye(n - p, dtype=J.dtype) - J_rr).at[:, :p].add(-J_rq / a))

        def solve(b):
            b_q, b_r = b[:p], b[p:]
            k_r = matvec(W_inv, b_r + matvec(J_rq, b_q) / a)
            return jnp.concatenate([(b_q + k_r[:p]) / a, k_r])

        return solve, structured

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


class Rodas4(AbstractRosenbrock):
    """Hairer & Wanner's RODAS: 6 stages, order 4 with an embedded order-3 estimate, L-stable,
    stiffly accurate, third-order dense output."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS4

    def order(self, terms):
        return 4


class Rodas5P(AbstractRosenbrock):
    """Steinebach's Rodas5P: 8 stages, order 5 with an embedded order-4 estimate, L-stable, stiffly
    accurate, fourth-order dense output."""

    tableau: ClassVar[RosenbrockTableau] = _RODAS5P

    def order(self, terms):
        return 5
