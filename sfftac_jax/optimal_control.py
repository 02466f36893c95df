"""The optimal-control bound: the least ISE any bounded torque achieves on a known plant (docs/bound.md).

min over u  int_0^t1 ||q(t) - q_d(t)||^2 dt
subject to  M(q) qdd + C(q, qd) qd + G(q) = u(t) + d(t),  [q, qd](0) = x0,  |u_i(t)| <= u_max,

with the plant, the reference and the disturbance known to the optimiser in advance. It is solved by
direct multiple shooting with CasADi and IPOPT: u piecewise constant on K equal intervals, each
interval integrated by fixed-step RK4 (the ISE integrand carried as an extra state, so the integral
is as accurate as the trajectory), the state at every node a decision variable tied to the next
by a defect constraint. K doubles until ISE* moves by less than `rel_tol` between two grids.

The plant is the two-link arm (closed form, eq. 55-57) or an arm from a robot description
(robots.URDFArm: M and C qd + G from the same URDF through adam-robotics' CasADi backend), with the
robot's reference and disturbance (without a robot: the paper's); `u_max` is a scalar or one limit per
joint. Each arm, reference and disturbance writes its own casadi expressions (`casadi_forward_dynamics`,
`casadi`), so nothing here asks which arm it has.

IPOPT finds a local optimum: ISE* is the least ISE found, an upper estimate of the true infimum,
and it is open-loop with perfect knowledge, so no causal controller of the same plant and torque
limit can do better than the infimum. casadi is imported on first use, never by the simulator.
"""

import contextlib
import functools
import math
import os
import tempfile
import time
from typing import NamedTuple

import jax
import numpy as np

from .disturbance import PaperDisturbance
from .plant import AbstractManipulator, TwoLinkArm
from .plant import casadi_bias as casadi_bias  # the two-link arm's closed form, kept here for its readers
from .plant import casadi_mass_matrix as casadi_mass_matrix
from .reference import PaperReference

DISTURBANCES = {
    "full": (True, True),
    "slow": (True, False),
    "none": (False, False),
}
"""disturbance= name -> (keep 2 sin t and cos 2t, keep the 100 Hz 0.5 sin(200 pi t))."""

DISTURBANCE_TERMS = {
    "full": "0.5 sin(200 pi t) + 2 sin t, 0.5 sin(200 pi t) + cos 2t",
    "slow": "2 sin t, cos 2t (the 100 Hz 0.5 sin(200 pi t) left out)",
    "none": "none",
}

COARSEST_DT = 0.04
"""The first control grid [s]: K0 = ceil(t1 / 0.04) intervals, then 2 K0, 4 K0, ..."""

H_MAX = {"full": 5e-4, "slow": 0.01, "none": 0.01}
"""Largest RK4 step [s] (docs/bound.md, "Accuracy"): 5e-4 s resolves the 100 Hz term (20 steps
per period: ISE within 2e-6 of DOP853 at rtol 1e-12), 0.01 s is enough for the smooth terms
(within 2e-6)."""

IPOPT_TOL = 1e-8
"""IPOPT's relative convergence tolerance (its `tol`)."""

SUCCESS = ("Solve_Succeeded",)
"""IPOPT return statuses counted as converged (not Solved_To_Acceptable_Level: looser tolerances)."""


class CasadiMissing(ImportError):
    """casadi is not installed: the bound needs the `bound` extra."""


def import_casadi():
    try:
        import casadi
    except ImportError:
        raise CasadiMissing('the bound command needs casadi: pip install -e ".[bound]"') from None
    return casadi


class BoundResult(NamedTuple):
    """The outcome for one initial state.

    ise_star: least ISE found on the finest grid [rad^2 s] (NaN unless `converged`); converged:
    every NLP solved (IPOPT Solve_Succeeded) and the last refinement moved ISE* by < rel_tol;
    status: IPOPT's status of the last solve, or why refinement stopped; t (K+1,) the nodes of the
    final grid [s]; u (K, n) the torque on [t_k, t_k+1) [N m]; q, qd (K+1, n) the trajectory at the
    nodes; history: (intervals, ISE, IPOPT status, IPOPT iterations) of each grid, the first one
    the best of `starts`, (label, ISE, IPOPT status) of each start on the first grid; solve_s: wall
    time of every solve together, solver construction (and jit compilation) included [s].
    """

    ise_star: float
    converged: bool
    status: str
    t: np.ndarray
    u: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    history: tuple[tuple[int, float, str, int], ...]
    starts: tuple[tuple[str, float, str], ...]
    solve_s: float


def plant_parameters(plant: AbstractManipulator) -> dict:
    """The plant's parameters as plain numbers (JSON-ready, `parameters()`): TwoLinkArm's seven, or a
    URDFArm's link scales, payload and armature."""
    if not getattr(plant, "parameter_fields", ()):
        raise TypeError(f"the bound needs an arm that names its parameters, got {type(plant).__name__}")
    return plant.parameters()


class CasadiModel(NamedTuple):
    """What the NLP needs of one plant with its robot's reference and disturbance, hashable (the NLP
    caches key on it): `key` identifies the arm and its numbers; `robot` is the robots.Robot whose
    reference and disturbance the NLP has (hashable by identity), None for the paper's."""

    key: tuple
    n: int
    robot: object = None


_MODELS: dict[CasadiModel, tuple] = {}
"""CasadiModel -> (arm, reference, disturbance) of the NLP."""


def casadi_model(plant: AbstractManipulator, robot=None) -> CasadiModel:
    """The CasadiModel of `plant` with the reference and disturbance of `robot` (a robots.Robot), or without a
    robot the paper's (PaperReference, PaperDisturbance), which only a two-joint arm can track and face."""
    n = plant.n_joints
    if robot is None and n != 2:
        raise TypeError(f"a {n}-joint arm needs its robot (reference, disturbance); the paper's are for two joints")
    # The arm's kind and static parts (the tree structure: for a URDFArm its parsed model) and its numbers.
    leaves, treedef = jax.tree.flatten(plant)
    key = (treedef, *(tuple(np.asarray(leaf, np.float64).ravel().tolist()) for leaf in leaves))
    model = CasadiModel(key, n, robot)
    task = (PaperReference(), PaperDisturbance()) if robot is None else (robot.reference, robot.disturbance_terms)
    _MODELS[model] = (plant, *task)
    return model


def casadi_reference(ca, t):
    """q_d(t) of PaperReference as a (2,) casadi expression."""
    return PaperReference().casadi(ca, t)


def casadi_disturbance(ca, t, disturbance: str):
    """d(t) of PaperDisturbance with the terms `disturbance` keeps, (2,)."""
    return PaperDisturbance().casadi(ca, t, *DISTURBANCES[disturbance])


def casadi_vector_field(ca, plant, disturbance: str = "full"):
    """f(t, x, u) -> (xdot (2n,), ||q - q_d(t)||^2) as a casadi Function; plant an arm (with the paper's
    reference and disturbance) or a CasadiModel."""
    model = plant if isinstance(plant, CasadiModel) else casadi_model(plant)
    n = model.n
    t, x, u = ca.SX.sym("t"), ca.SX.sym("x", 2 * n), ca.SX.sym("u", n)
    q, qd = x[:n], x[n:]
    arm, reference, disturbance_terms = _MODELS[model]
    qdd = arm.casadi_forward_dynamics(ca, q, qd, u + disturbance_terms.casadi(ca, t, *DISTURBANCES[disturbance]))
    e = q - reference.casadi(ca, t)
    return ca.Function("f", [t, x, u], [ca.vertcat(qd, qdd), ca.sumsqr(e)], ["t", "x", "u"], ["xdot", "l"])


def casadi_interval(ca, f, dt: float, substeps: int):
    """F(t0, x, u) -> (x(t0 + dt), int_t0^t0+dt ||q - q_d||^2): `substeps` RK4 steps, u held."""
    nx, nu = f.size1_in(1), f.size1_in(2)
    t0, x, u = ca.SX.sym("t0"), ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    h = dt / substeps
    y, J = x, 0.0
    for i in range(substeps):
        t = t0 + i * h
        k1, l1 = f(t, y, u)
        k2, l2 = f(t + h / 2, y + h / 2 * k1, u)
        k3, l3 = f(t + h / 2, y + h / 2 * k2, u)
        k4, l4 = f(t + h, y + h * k3, u)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        J = J + h / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
    return ca.Function("F", [t0, x, u], [y, J], ["t0", "x", "u"], ["xf", "J"])


def substeps_for(dt: float, disturbance: str) -> int:
    return max(1, math.ceil(dt / H_MAX[disturbance] - 1e-9))


class Grid(NamedTuple):
    """K equal control intervals over [0, t1], each integrated by `substeps` RK4 steps."""

    t1: float
    K: int
    substeps: int

    @property
    def t(self) -> np.ndarray:
        return np.linspace(0.0, self.t1, self.K + 1)


def rollout(
    plant, x0, u, t1: float, *, disturbance: str = "slow", substeps: int | None = None
) -> tuple[np.ndarray, float]:
    """Integrate a piecewise-constant torque u (K, n) on K equal intervals of [0, t1] with the
    NLP's own integrator (`substeps` RK4 steps per interval; default: steps of at most H_MAX);
    plant an arm (with the paper's reference and disturbance) or a CasadiModel.

    Returns the states at the K + 1 nodes (K+1, 2n) and the ISE [rad^2 s].
    """
    ca = import_casadi()
    u = np.asarray(u, dtype=float)
    K, nu = u.shape
    nx = 2 * nu
    dt = t1 / K
    F = casadi_interval(ca, casadi_vector_field(ca, plant, disturbance), dt, substeps or substeps_for(dt, disturbance))
    # One mapaccum over the intervals, the running ISE carried as an extra state.
    t0, y, uk = ca.SX.sym("t0"), ca.SX.sym("y", nx + 1), ca.SX.sym("u", nu)
    xf, J = F(t0, y[:nx], uk)
    step = ca.Function("step", [y, ca.vertcat(t0, uk)], [ca.vertcat(xf, y[nx] + J)])
    y0 = np.concatenate([np.asarray(x0, dtype=float), [0.0]])
    ys = np.asarray(step.mapaccum(K)(y0, np.column_stack([np.arange(K) * dt, u]).T)).T
    return np.vstack([y0[:nx], ys[:, :nx]]), float(ys[-1, nx])


@functools.lru_cache(maxsize=32)
def nlp_problem(model: CasadiModel, disturbance: str, grid: Grid) -> tuple[dict, object]:
    """The multiple-shooting NLP on `grid` for the plant of `model`: casadi's nlp dict
    (x = [vec(X (2n, K+1)), vec(U (n, K))], f = ISE, g = defects) and fg(x) -> (f, g)."""
    ca = import_casadi()
    K, dt, n = grid.K, grid.t1 / grid.K, model.n
    f = casadi_vector_field(ca, model, disturbance)
    F = casadi_interval(ca, f, dt, grid.substeps).map(K)
    X = ca.MX.sym("X", 2 * n, K + 1)
    U = ca.MX.sym("U", n, K)
    xf, J = F(ca.DM(grid.t[:-1]).T, X[:, :-1], U)
    nlp = {"x": ca.vertcat(ca.vec(X), ca.vec(U)), "f": ca.sum2(J), "g": ca.vec(xf - X[:, 1:])}
    return nlp, ca.Function("fg", [nlp["x"]], [nlp["f"], nlp["g"]])


@functools.lru_cache(maxsize=32)
def nlp_solver(model: CasadiModel, disturbance: str, grid: Grid, jit: bool, ipopt: tuple):
    """IPOPT on `nlp_problem`. x0 and u_max enter as variable bounds at call time, so one solver
    (and, with jit, one compilation) serves every initial state and torque limit on a plant and grid."""
    ca = import_casadi()
    nlp, _ = nlp_problem(model, disturbance, grid)
    opts = {"print_time": False, "show_eval_warnings": False, "ipopt": {"print_level": 0, "sb": "yes", **dict(ipopt)}}
    if not jit:
        return ca.nlpsol("bound", "ipopt", nlp, opts)
    # CasADi writes the generated C (jit_tmp*.c, ~1 MB) into the current folder and the objects into `directory`,
    # and leaves them there if the process is killed: compile inside a private temporary folder, removed even on
    # error. The loaded library needs no file once built, so CasADi's own clean-up (which would warn about the
    # removed folder at exit) is off.
    with tempfile.TemporaryDirectory(prefix="sfftac-bound-jit-") as tmp, _working_directory(tmp):
        opts |= {"jit": True, "compiler": "shell", "jit_cleanup": False,
                 "jit_options": {"flags": ["-O1"], "verbose": False, "directory": tmp + os.sep, "cleanup": False}}
        return ca.nlpsol("bound", "ipopt", nlp, opts)


@contextlib.contextmanager
def _working_directory(path: str):
    """Run the body with `path` as the current folder, restoring the previous one even on error."""
    previous = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(previous)


def start_point(fg, x0, grid: Grid, u_max, u_guess, x_guess):
    """The NLP's starting point and bounds (w0, lbx, ubx); ValueError if f or g is not finite there."""
    K, nx = grid.K, len(x0)
    u_max = np.broadcast_to(np.asarray(u_max, np.float64), (nx // 2,))
    lbX, ubX = np.full((nx, K + 1), -np.inf), np.full((nx, K + 1), np.inf)
    lbX[:, 0] = ubX[:, 0] = x0
    lbx = np.concatenate([lbX.ravel(order="F"), np.tile(-u_max, K)])
    ubx = np.concatenate([ubX.ravel(order="F"), np.tile(u_max, K)])
    w0 = np.concatenate([np.asarray(x_guess, dtype=float).T.ravel(order="F"), np.asarray(u_guess).T.ravel(order="F")])
    w0 = np.clip(w0, lbx, ubx)
    if not all(np.all(np.isfinite(np.asarray(v))) for v in fg(w0)):
        raise ValueError(f"the NLP from x0 = {np.asarray(x0).tolist()} cannot start: its first point does not evaluate")
    return w0, lbx, ubx


def solve_grid(solver, fg, x0, grid: Grid, u_max, u_guess, x_guess):
    """One NLP solve: (ISE, u (K, n), x (K+1, 2n), IPOPT status, iterations).

    Raises ValueError if the objective or the defects are not finite at the starting point."""
    K, nx = grid.K, len(x0)
    w0, lbx, ubx = start_point(fg, x0, grid, u_max, u_guess, x_guess)
    sol = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
    stats = solver.stats()
    w = np.asarray(sol["x"]).ravel()
    x = w[: nx * (K + 1)].reshape(K + 1, nx)
    u = w[nx * (K + 1) :].reshape(K, nx // 2)
    return float(sol["f"]), u, x, stats["return_status"], int(stats.get("iter_count", -1))


def warm_start_on_grid(t_grid: np.ndarray, warm_start, x0, u_max) -> tuple[np.ndarray, np.ndarray]:
    """(u (K, n), x (K+1, 2n)) on the grid from a sampled trajectory (t, u, x) or zero torque."""
    K, nx = t_grid.size - 1, len(x0)
    if warm_start is None:
        return np.zeros((K, nx // 2)), np.tile(np.asarray(x0, dtype=float), (K + 1, 1))
    ts, us, xs = (np.asarray(a, dtype=float) for a in warm_start)
    if not all(np.all(np.isfinite(a)) for a in (ts, us, xs)):
        raise ValueError("the warm start holds NaN or inf")
    mid = 0.5 * (t_grid[:-1] + t_grid[1:])
    u = np.stack([np.interp(mid, ts, us[:, i]) for i in range(nx // 2)], axis=1)
    x = np.stack([np.interp(t_grid, ts, xs[:, i]) for i in range(nx)], axis=1)
    u_max = np.broadcast_to(np.asarray(u_max, np.float64), (nx // 2,))
    return np.clip(u, -u_max, u_max), x


def first_grid(t1: float, coarsest_dt: float, disturbance: str) -> Grid:
    K = max(1, math.ceil(t1 / coarsest_dt - 1e-9))
    return Grid(t1, K, substeps_for(t1 / K, disturbance))


def check_startable(
    x0, plant, t1: float, u_max, *, disturbance: str = "slow", coarsest_dt: float = COARSEST_DT, robot=None
) -> None:
    """Raise ValueError if the NLP of `ise_lower_bound` cannot start from zero torque at rest at x0
    (what a command checks for every state before it writes anything)."""
    grid = first_grid(t1, coarsest_dt, disturbance)
    _, fg = nlp_problem(casadi_model(plant, robot), disturbance, grid)
    u, x = warm_start_on_grid(grid.t, None, x0, u_max)
    start_point(fg, x0, grid, u_max, u, x)


def ise_lower_bound(
    x0,
    plant: AbstractManipulator | None = None,
    t1: float = 10.0,
    u_max=30.0,
    *,
    robot=None,
    disturbance: str = "slow",
    warm_start: tuple | list[tuple] | None = None,
    zero_start: bool = True,
    rel_tol: float = 5e-3,
    coarsest_dt: float = COARSEST_DT,
    max_refinements: int = 3,
    ipopt: dict | None = None,
    jit: bool = False,
) -> BoundResult:
    """The least ISE over [0, t1] found for |u_i| <= u_max (a scalar or per joint) on `plant` from
    x0 = [q, qd] (2n,); robot: the robots.Robot of a URDFArm plant (its reference and disturbance).

    warm_start: (t (S,), u (S, n), x (S, 2n)) of a trajectory to start from (e.g. a controller's
    rollout), interpolated onto the first grid, or a list of them; with zero_start, zero torque
    at rest at x0 is a start too. The first grid has ceil(t1 / coarsest_dt) intervals and is
    solved from every start (the NLP has local optima: docs/bound.md); the best converged
    solution is refined: each refinement doubles the intervals, warm-started from the previous
    solution (which is feasible on the finer grid), until ISE* moves by less than rel_tol
    (relative) or max_refinements doublings are spent. disturbance: "full", "slow" (default:
    the 100 Hz term left out, docs/bound.md) or "none". ipopt: extra IPOPT options. jit: compile
    the NLP's functions with the system C compiler (gcc): ~6 s once per plant and grid, then each
    solve ~4x faster; solvers are cached, so it pays from a handful of states on one plant.

    Raises ValueError for an infeasible problem statement (non-finite x0 or warm start, u_max <= 0
    or not finite, t1 <= 0) or an NLP whose starting point does not evaluate (e.g. qd(0) so large
    that the first grid's RK4 overflows); a non-converged NLP is not an error: `converged` is
    False, ise_star is NaN and `status` says why.
    """
    import_casadi()
    plant = TwoLinkArm() if plant is None else plant
    model = casadi_model(plant, robot)
    x0 = np.asarray(x0, dtype=float)
    if x0.shape != (2 * model.n,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"the initial state must be {2 * model.n} finite numbers [q, qd], got {x0.tolist()}")
    u_arr = np.asarray(u_max, np.float64)
    if u_arr.shape not in ((), (model.n,)) or not (np.all(np.isfinite(u_arr)) and np.all(u_arr > 0)):
        raise ValueError(f"u_max must be finite numbers > 0 (a scalar or one per joint), got {u_arr.tolist()}")
    if not (math.isfinite(t1) and t1 > 0):
        raise ValueError(f"t1 must be a finite number > 0, got {t1}")
    if disturbance not in DISTURBANCES:
        raise ValueError(f"disturbance must be one of {sorted(DISTURBANCES)}, got {disturbance!r}")
    ipopt = tuple(sorted({"tol": IPOPT_TOL, "max_iter": 1000, **(ipopt or {})}.items()))

    grid = first_grid(t1, coarsest_dt, disturbance)
    warm = [] if warm_start is None else list(warm_start) if isinstance(warm_start, list) else [warm_start]
    guesses = [(f"warm_start[{i}]", *warm_start_on_grid(grid.t, w, x0, u_max)) for i, w in enumerate(warm)]
    if zero_start or not guesses:
        guesses.append(("zero", *warm_start_on_grid(grid.t, None, x0, u_max)))
    history, starts, start = [], [], time.perf_counter()
    while True:
        solver, (_, fg) = nlp_solver(model, disturbance, grid, jit, ipopt), nlp_problem(model, disturbance, grid)
        solved = [solve_grid(solver, fg, x0, grid, u_max, u_guess, x_guess) for _, u_guess, x_guess in guesses]
        if not history:
            starts = [(label, r[0], r[3]) for (label, _, _), r in zip(guesses, solved, strict=True)]
        ok = [r for r in solved if r[3] in SUCCESS]
        ise, u, x, status, iters = min(ok, key=lambda r: r[0]) if ok else solved[0]
        history.append((grid.K, ise, status, iters))
        if status not in SUCCESS:
            converged, reason = False, f"IPOPT: {status} on {grid.K} intervals"
            break
        if len(history) > 1 and abs(ise - history[-2][1]) < rel_tol * abs(ise):
            converged, reason = True, status
            break
        if len(history) > max_refinements:
            converged, reason = False, f"ISE* still moved by more than {rel_tol * 100:.3g} % on {grid.K} intervals"
            break
        # Piecewise-constant torque on K intervals is the same torque on 2K: the next start is feasible.
        u_guess = np.repeat(u, 2, axis=0)
        grid = Grid(t1, 2 * grid.K, substeps_for(t1 / (2 * grid.K), disturbance))
        x_guess = rollout(model, x0, u_guess, t1, disturbance=disturbance, substeps=grid.substeps)[0]
        guesses = [("refined", u_guess, x_guess)]
    return BoundResult(
        ise_star=ise if converged else math.nan,
        converged=converged,
        status=reason,
        t=grid.t,
        u=u,
        q=x[:, : model.n],
        qd=x[:, model.n :],
        history=tuple(history),
        starts=tuple(starts),
        solve_s=time.perf_counter() - start,
    )
