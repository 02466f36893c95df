"""`bound`: the least ISE any torque |u_i| <= u_max achieves from each initial state (docs/bound.md)."""

import argparse
import math
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from ..cli import (
    UsageError,
    add_plant_arguments,
    add_robot_argument,
    int_type,
    positive_float,
    positive_int,
    resolve_robot,
    seed_int,
)
from ..gains import SFFTACGains
from ..io import output_set, prepare_out_dir, write_json, write_npz
from ..metrics import ise
from ..optimal_control import (
    COARSEST_DT,
    DISTURBANCE_TERMS,
    DISTURBANCES,
    H_MAX,
    IPOPT_TOL,
    CasadiMissing,
    casadi_model,
    check_startable,
    import_casadi,
    ise_lower_bound,
    plant_parameters,
    rollout,
)
from ..plant import AbstractManipulator
from ..simulate import simulate
from ..uncertainty import PlantSpread, plant_row, plants_to_arrays, sample_plants
from .montecarlo import load_ics
from .simulate import check_horizon

CONTROLLERS = ("sfftac", "nsftsmc")
DEFAULT_REL_TOL = 5e-3
DEFAULT_MAX_REFINEMENTS = 3
U_MAX_LIMIT = 1000.0
"""Largest --u-max [N m]: 33x the paper's 30 N m, far past any torque the two-link arm's tracking asks for; a limit
of 1e300 N m reaches IPOPT as bounds it cannot scale, and the bound that comes back means nothing."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "bound",
        help="optimal-control lower estimate of the ISE: bound.npz, summary.json",
        description=(
            "For each initial state, the least ISE over [0, t1] found for any torque |u_i| <= u_max on the "
            "true plant with the disturbance known in advance (direct multiple shooting, CasADi + IPOPT, "
            "started from SFFTAC's and NSFTSMC's rollouts and from zero torque). Initial states: the robot's two cases "
            "(default; two-link: the paper's), the rows [q, qd] of --ics, or --n states drawn as montecarlo draws "
            "them. "
            "Writes DIR/bound.npz and DIR/summary.json (docs/bound.md). Needs casadi: pip install -e \".[bound]\"."
        ),
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--n", type=positive_int, default=None,
                     help="number of states drawn from montecarlo's default distribution (two-link: q in [-pi, pi]^2, "
                          "qd in [-1, 1]^2)")
    src.add_argument("--ics", metavar="FILE.npy", help="initial states: an (N, 2n) array of rows [q, qd]")
    add_robot_argument(p)
    p.add_argument("--seed", type=seed_int, default=0, help="with --n: PRNG seed of the draw (default 0)")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s], a multiple of 0.01 (default 10)")
    p.add_argument("--u-max", type=positive_float, default=None,
                   help="torque limit on each joint [N m] (two-link only; default 30; other robots: their own limits)")
    p.add_argument("--disturbance", choices=sorted(DISTURBANCES), default="slow",
                   help="terms of d(t) the optimiser knows: slow (default: 2 sin t, cos 2t; the 100 Hz term changes "
                        "ISE* by < 1e-4, docs/bound.md), full (all, 25-40x slower), none")
    p.add_argument("--rel-tol", type=positive_float, default=DEFAULT_REL_TOL,
                   help=f"refine until ISE* moves by less than this fraction (default {DEFAULT_REL_TOL:g})")
    p.add_argument("--max-refinements", type=int_type(0, 30), default=DEFAULT_MAX_REFINEMENTS,
                   help=f"doublings of the {COARSEST_DT:g} s control grid at most (default {DEFAULT_MAX_REFINEMENTS})")
    p.add_argument("--jit", action=argparse.BooleanOptionalAction, default=None,
                   help="compile the NLP with the system C compiler: ~7 s once per grid, then ~5x faster per state "
                        "(default: on for the two-link arm when gcc is on the PATH; off for other robots, whose "
                        "NLP is too large to compile in useful time)")
    add_plant_arguments(p)
    p.add_argument("--plant-seed", type=seed_int, default=0,
                   help="with a plant spread or payload: PRNG seed of the true plants, one per state, drawn as "
                        "sample_plants(PRNGKey(seed), N) (the tuner's held-out plants: 2000; default 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.set_defaults(run=run)


def initial_states(args, robot) -> tuple[np.ndarray, dict]:
    if args.ics is not None:
        return load_ics(args.ics, robot.n), {"source": "file", "file": args.ics}
    if args.n is not None:
        x0s = robot.sample_states(jax.random.PRNGKey(args.seed), args.n)
        q_range = [np.asarray(v).tolist() for v in robot.sample_q_range]  # two-link: [-pi, pi], else per joint
        return x0s, {"source": "uniform", "seed": args.seed, "q_range": q_range, "qd_range": list(robot.qd_range)}
    return robot.case_states(), {"source": robot.cases_name, "cases": sorted(robot.cases)}


def check_args(args) -> None:
    check_horizon(args.t1)
    if not math.isfinite(args.rel_tol) or not 0 < args.rel_tol < 1:
        raise UsageError(f"--rel-tol must lie in (0, 1), got {args.rel_tol:g}")
    if args.max_refinements < 1:
        raise UsageError(f"--max-refinements must be >= 1 (refinement needs two grids), got {args.max_refinements}")
    if args.u_max is not None and args.u_max > U_MAX_LIMIT:
        raise UsageError(f"--u-max must be at most {U_MAX_LIMIT:g} N m, got {args.u_max:g}")
    try:
        import_casadi()
    except CasadiMissing as e:
        raise UsageError(str(e)) from None
    if args.jit is None:
        # gcc on the NLP of a 6-joint arm's CRBA + RNEA ran for minutes at 4 GB and did not finish: the
        # default is on for the two-link arm only.
        args.jit = shutil.which("gcc") is not None and args.robot == "two-link"
    elif args.jit and shutil.which("gcc") is None:
        raise UsageError("--jit needs a C compiler (gcc) on the PATH")


def true_plants(args, n: int, robot) -> tuple[AbstractManipulator, list[AbstractManipulator]]:
    """The true plant of each state, as a batch and one by one: the robot's, or drawn from --plant-spread /
    --payload with --plant-seed."""
    spread = PlantSpread(args.plant_spread, args.payload)
    batch = sample_plants(jax.random.PRNGKey(args.plant_seed), n, spread, robot.true_arm)
    return batch, [plant_row(batch, i) for i in range(n)]


def controller_rollouts(x0s: np.ndarray, plants: list, t1: float, u_max: float, robot) -> dict:
    """ISE (NaN where the solve failed) and the rollouts of both controllers (paper gains, the same u_max),
    each state on its true plant."""
    gains = SFFTACGains(u_max=u_max)
    out = {}
    for name in CONTROLLERS:
        loop = robot.closed_loop(name, gains)
        trajs = [simulate(loop.with_plant(plant), jnp.asarray(x0), t1) for x0, plant in zip(x0s, plants, strict=True)]
        out[name] = {
            "ise": np.array([float(ise(tr.t, tr.z1)) if bool(tr.success) else math.nan for tr in trajs]),
            "trajectories": trajs,
        }
    return out


def warm_starts(rollouts: dict, i: int) -> tuple[list, list[str]]:
    """The (t, u, x) of every controller whose rollout from state i succeeded, and their names."""
    starts, names = [], []
    for name, r in rollouts.items():
        if math.isfinite(r["ise"][i]):
            tr = r["trajectories"][i]
            x = np.concatenate([np.asarray(tr.q), np.asarray(tr.qd)], axis=1)
            starts.append((np.asarray(tr.t), np.asarray(tr.u), x))
            names.append(name)
    return starts, names


def on_common_grid(result, K: int, x0, model, t1: float, disturbance: str) -> tuple[np.ndarray, np.ndarray]:
    """u (K, n) and x (K+1, 2n) of `result` on K intervals (a multiple of its own): u repeated, the
    nodes in between from the NLP's integrator (model: the plant's optimal_control.CasadiModel)."""
    k = result.u.shape[0]
    if k == K:
        return result.u, np.concatenate([result.q, result.qd], axis=1)
    u = np.repeat(result.u, K // k, axis=0)
    return u, rollout(model, x0, u, t1, disturbance=disturbance)[0]


def mean_where_finite(x: np.ndarray) -> float | None:
    """The mean over the finite entries (converged states, successful rollouts); None if there are none."""
    finite = np.isfinite(x)
    return float(np.mean(x[finite])) if finite.any() else None


def run(args: argparse.Namespace) -> int:
    check_args(args)
    robot = resolve_robot(args)
    # The torque limit: the robot's own per joint, or for a robot without (u_max None: the two-link arm) the
    # gains' u_max, --u-max or the paper's 30 N m.
    if args.u_max is not None and robot.u_max is not None:
        limits = robot.describe()["u_max"]
        raise UsageError(f"--u-max: {robot.name}'s torque limits come from its description ({limits} N m)")
    u_max = None if robot.u_max is not None else 30.0 if args.u_max is None else args.u_max
    limit = u_max if robot.u_max is None else np.asarray(robot.u_max)
    x0s, source = initial_states(args, robot)
    plant_batch, plants = true_plants(args, len(x0s), robot)
    for i, (x0, plant) in enumerate(zip(x0s, plants, strict=True)):
        try:
            check_startable(x0, plant, args.t1, limit, disturbance=args.disturbance, robot=robot)
        except ValueError as e:
            raise UsageError(f"state {i}: {e}") from None
    out = prepare_out_dir(args.out)
    start = time.perf_counter()
    rollouts = controller_rollouts(x0s, plants, args.t1, 30.0 if u_max is None else u_max, robot)
    rollouts_s = time.perf_counter() - start
    results, start_names = [], []
    for i, x0 in enumerate(tqdm(x0s, desc="bound", unit="state", disable=args.no_progress)):
        ws, names = warm_starts(rollouts, i)
        try:
            results.append(ise_lower_bound(
                x0, plants[i], args.t1, limit, robot=robot, disturbance=args.disturbance, warm_start=ws,
                rel_tol=args.rel_tol, max_refinements=args.max_refinements, jit=args.jit,
            ))
        except ValueError as e:
            raise UsageError(f"state {i}: {e}") from None
        start_names.append({f"warm_start[{j}]": name for j, name in enumerate(names)} | {"zero": "zero torque"})

    K = max(r.u.shape[0] for r in results)
    grids = [on_common_grid(r, K, x0, casadi_model(plant, robot), args.t1, args.disturbance)
             for r, x0, plant in zip(results, x0s, plants, strict=True)]
    n = robot.n
    ise_star = np.array([r.ise_star for r in results])
    converged = np.array([r.converged for r in results])
    arrays = {
        "x0": x0s,
        "ise_star": ise_star,
        "converged": converged,
        "t": np.linspace(0.0, args.t1, K + 1),
        "u": np.stack([u for u, _ in grids]),
        "q": np.stack([x[:, :n] for _, x in grids]),
        "qd": np.stack([x[:, n:] for _, x in grids]),
        "intervals": np.array([r.u.shape[0] for r in results]),
        **plants_to_arrays(plant_batch),
        # The settings that change ISE*, so that a reader (the tuner's optimality gap) can check them.
        "t1": np.float64(args.t1),
        "u_max": np.float64(u_max) if robot.u_max is None else np.asarray(robot.u_max, np.float64),
        "disturbance": np.str_(args.disturbance),
    }
    for name in CONTROLLERS:
        arrays[f"{name}_ise"] = rollouts[name]["ise"]
        arrays[f"{name}_ratio"] = rollouts[name]["ise"] / ise_star

    rows = [
        {
            "x0": x0,
            "plant": plant_parameters(plants[i]),
            "ise_star": r.ise_star,
            "converged": r.converged,
            "status": r.status,
            "intervals": r.u.shape[0],
            "dt": args.t1 / r.u.shape[0],
            "history": [{"intervals": k, "ise": j, "ipopt_status": s, "iterations": it} for k, j, s, it in r.history],
            "solve_s": r.solve_s,
            "starts": [{"start": start_names[i][label], "ise": j, "ipopt_status": st} for label, j, st in r.starts],
            **{f"{name}_ise": rollouts[name]["ise"][i] for name in CONTROLLERS},
            **{f"{name}_ratio": arrays[f"{name}_ratio"][i] for name in CONTROLLERS},
        }
        for i, (x0, r) in enumerate(zip(x0s, results, strict=True))
    ]
    solve_s = np.array([r.solve_s for r in results])
    ok = converged
    summary = {
        "robot": robot.describe(),
        "n": int(x0s.shape[0]),
        "initial_states": source,
        "settings": {
            "t1": args.t1,
            "u_max": u_max if robot.u_max is None else [float(x) for x in robot.u_max],
            "disturbance": args.disturbance,
            "disturbance_terms": DISTURBANCE_TERMS[args.disturbance],
            "plant": {"name": robot.true_arm_name, **plant_parameters(robot.true_arm)},
            "plants": {**PlantSpread(args.plant_spread, args.payload).describe(robot.true_arm),
                       "seed": args.plant_seed},
            "solver": f"direct multiple shooting, CasADi {import_casadi().__version__} + IPOPT (MUMPS), exact Hessian",
            "control": "piecewise constant on equal intervals",
            "integrator": f"fixed-step RK4, steps <= {H_MAX[args.disturbance]:g} s, ISE integrand as an extra state",
            "coarsest_dt": COARSEST_DT,
            "refinement": "intervals doubled until |ISE*(2K) - ISE*(K)| < rel_tol ISE*(2K)",
            "rel_tol": args.rel_tol,
            "max_refinements": args.max_refinements,
            "ipopt_tol": IPOPT_TOL,
            "jit": args.jit,
            "starts": "the first grid is solved from each controller's rollout (paper gains, the same u_max) and from "
            "zero torque at rest; the best converged solution is refined",
            "controllers": "paper gains, full disturbance, saturation at u_max; ISE by the trapezoid rule on 0.01 s",
        },
        "mean_ise_star": mean_where_finite(ise_star),
        "n_converged": int(ok.sum()),
        "n_not_converged": int((~ok).sum()),
        "not_converged": [i for i in range(len(results)) if not ok[i]],
        **{f"mean_{name}_ratio": mean_where_finite(arrays[f"{name}_ratio"]) for name in CONTROLLERS},
        "timing": {
            "total_s": time.perf_counter() - start,
            "controller_rollouts_s": rollouts_s,
            "solve_s_mean": float(solve_s.mean()),
            "solve_s_max": float(solve_s.max()),
        },
        "states": rows,
    }
    with output_set(out) as stage:  # both files appear together or not at all
        write_npz(stage / "bound.npz", **arrays)
        write_json(stage / "summary.json", summary)
    print(f"wrote {out / 'bound.npz'} and {out / 'summary.json'}: {int(ok.sum())} of {len(results)} converged")
    return 0
