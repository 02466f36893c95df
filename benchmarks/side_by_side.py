"""The same initial states through this project, a SciPy solve_ivp loop and a Numba RK4 loop, at equal accuracy.

    python -m benchmarks.side_by_side [--n 1024] [--t1 10] [--scipy-subset 8] [--scipy-method RK45]
                                      [--numba-dt 1e-5] [--numba-subset N] [--out FILE.json]

(a) the project: its Monte-Carlo function `sfftac_jax.montecarlo.run_rollouts` (sharded over every CPU
    device) with the default accurate solve; it computes the metrics on the 0.01 s grid, the others only
    final states;
(b) SciPy: `solve_ivp` over the states one at a time, NumPy vector field (benchmarks/model_numpy.py);
(c) Numba: fixed-step classic RK4, `prange` over the states on every core (benchmarks/model_numba.py).

Accuracy is checked, not assumed: every method's final q(t1) is compared with a much finer solve (adaptive
Tsit5 at rtol = atol = --reference-rtol, default 1e-11) of the same states, and the script fails (exit 1,
after writing the JSON) unless every method's max |q(t1) - q_ref(t1)| is at most --tol-final (1e-6 rad).
SciPy is too slow for 1024 rollouts: it runs on the first --scipy-subset states and its time per rollout
is extrapolated to n (the table says so).
"""

import argparse
import sys
import time

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import diffrax  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.simulate import SolverConfig  # noqa: E402

from .common import add_common_args, check_out, final_q, rollouts, save, solver_from_args, table, timed  # noqa: E402
from .model_numba import rk4_batch  # noqa: E402
from .model_numpy import loop_parameters, solve_ivp_final_states  # noqa: E402

ENGINES = ("queue", "map")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.side_by_side", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 2)[2],
    )
    p.add_argument("--n", type=positive_int, default=1024, help="initial states (default 1024)")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--project-rtol", type=positive_float, default=None,
                   help="rtol = atol of the project's adaptive solve (default: ACCURATE's tolerances)")
    p.add_argument("--chunk", type=positive_int, default=None, help="rollouts per compiled call (default: all n)")
    p.add_argument("--pi", action="store_true",
                   help="PI step-size control (pcoeff 0.4, icoeff 0.3) instead of ACCURATE's I control")
    p.add_argument("--engine", choices=ENGINES, default="queue",
                   help="run_rollouts' engine: queue (default) or map (sfftac_jax/montecarlo.py)")
    p.add_argument("--lanes", type=positive_int, default=None,
                   help="rollouts vmapped together per device (default: run_rollouts' choice)")
    p.add_argument("--reference-rtol", type=positive_float, default=1e-11,
                   help="rtol = atol of the reference Tsit5 solve (default 1e-11)")
    p.add_argument("--scipy-subset", type=positive_int, default=8, help="states run through SciPy (default 8)")
    p.add_argument("--scipy-method", default="RK45", choices=("RK45", "DOP853", "LSODA", "Radau", "BDF"),
                   help="solve_ivp method (default RK45, solve_ivp's default)")
    p.add_argument("--scipy-rtol", type=positive_float, default=1e-8, help="rtol = atol of solve_ivp (default 1e-8)")
    p.add_argument("--numba-dt", type=positive_float, default=1e-5, help="RK4 step [s] (default 1e-5)")
    p.add_argument("--numba-subset", type=positive_int, default=None,
                   help="states run through Numba (default all n); its time is extrapolated to n")
    p.add_argument("--tol-final", type=positive_float, default=1e-6,
                   help="required max |q(t1) - q_ref(t1)| [rad] (default 1e-6)")
    add_common_args(p, "side_by_side")
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    n_steps = int(round(args.t1 / args.numba_dt))
    if abs(n_steps * args.numba_dt - args.t1) > 1e-9 * args.t1:
        parser.error(f"--numba-dt {args.numba_dt} does not divide --t1 {args.t1}")
    out = check_out(args.out)
    loop = paper_closed_loop()
    x0s = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), args.n))
    n_dev = len(jax.devices())
    rows = []

    project_solver = solver_from_args("accurate", rtol=args.project_rtol, pi=args.pi)
    runs = [rollouts(args.engine, loop, x0s, args.t1, project_solver, n_dev, args.chunk, args.lanes)
            for _ in range(args.repeats)]
    q_project = final_q(runs[0].metrics, args.t1)
    rows.append(_row(f"project (montecarlo.run_rollouts, engine {args.engine})",
                     f"Tsit5 rtol={project_solver.rtol:g} atol={project_solver.atol:g}{' PI' if args.pi else ''}, "
                     f"{n_dev} devices, "
                     f"lanes={runs[0].lanes}", args.n, args.n, [r.run_s for r in runs], min(r.compile_s for r in runs)))

    reference_solver = SolverConfig(diffrax.Tsit5(), rtol=args.reference_rtol, atol=args.reference_rtol, dt=1e-4,
                                    max_steps=4_000_000)
    reference = rollouts(args.engine, loop, x0s, args.t1, reference_solver, n_dev, args.chunk, args.lanes,
                         desc="reference")
    reference_s = reference.run_s
    q_ref = final_q(reference.metrics, args.t1)
    if not (np.all(reference.metrics["success"]) and np.all(runs[0].metrics["success"])):
        failed = np.flatnonzero(~(reference.metrics["success"] & runs[0].metrics["success"]))
        print(f"error: the project or reference rollout failed from initial state(s) {failed.tolist()}; "
              "nothing written", file=sys.stderr)
        return 2

    P = loop_parameters(loop)
    X = np.hstack([x0s, np.zeros((args.n, 3))])
    n_numba = min(args.numba_subset or args.n, args.n)
    start = time.perf_counter()
    rk4_batch(X[:1], P, args.numba_dt, 1)  # compile (or load Numba's cache)
    numba_compile_s = time.perf_counter() - start
    times, y_numba = timed(lambda: rk4_batch(X[:n_numba], P, args.t1, n_steps), args.repeats)
    rows.append(_row("numba RK4 (prange)", f"dt={args.numba_dt:g}, {numba_threads()} threads", n_numba, args.n,
                     times, numba_compile_s))

    n_scipy = min(args.scipy_subset, args.n)
    start = time.perf_counter()
    y_scipy, nfev = solve_ivp_final_states(x0s[:n_scipy], P, args.t1, method=args.scipy_method,
                                           rtol=args.scipy_rtol, atol=args.scipy_rtol)
    rows.append(_row("scipy solve_ivp loop", f"{args.scipy_method} rtol=atol={args.scipy_rtol:g}", n_scipy, args.n,
                     [time.perf_counter() - start], 0.0))

    errors = [np.abs(q_project - q_ref).max(axis=1), np.abs(y_numba[:, :2] - q_ref[:n_numba]).max(axis=1),
              np.abs(y_scipy[:, :2] - q_ref[:n_scipy]).max(axis=1)]
    for row, err in zip(rows, errors, strict=True):
        row["max_final_error"] = float(err.max())
        row["final_errors"] = err
        row["accurate"] = bool(err.max() <= args.tol_final)
    for row in rows:
        row["project_speedup"] = rows[0]["rollouts_per_s"] / row["rollouts_per_s"]

    print(table(rows, [("method", "method", ""), ("setting", "setting", ""), ("states_run", "states", "d"),
                       ("best_s", "run s", ".2f"), ("extrapolated_s", f"s for {args.n}", ".1f"),
                       ("rollouts_per_s", "rollouts/s", ".2f"), ("max_final_error", "max |dq(t1)|", ".1e"),
                       ("accurate", "<= tol", ""), ("project_speedup", "project x", ".1f")]))
    print(f"reference ({reference_solver.rtol:g}) took {reference_s:.1f} s; SciPy used {int(nfev.sum())} RHS calls "
          f"for {n_scipy} states; times for subsets are extrapolated per rollout to n = {args.n}")
    accurate = all(r["accurate"] for r in rows)
    config = {k: v for k, v in vars(args).items() if k != "out"}
    save(out, "side_by_side", config, rows, reference={"rtol": args.reference_rtol, "seconds": reference_s},
         accuracy_met=accurate, x0=x0s)
    if not accurate:
        failed = ", ".join(r["method"] for r in rows if not r["accurate"])
        print(f"ACCURACY NOT MET (> {args.tol_final:g} rad): {failed}")
        return 1
    return 0


def _row(method, setting, states_run, n, times, compile_s) -> dict:
    best = min(times)
    return {"method": method, "setting": setting, "states_run": states_run, "run_s": times, "best_s": best,
            "compile_s": compile_s, "rollouts_per_s": states_run / best, "extrapolated_s": best * n / states_run}


def numba_threads() -> int:
    import numba

    return numba.get_num_threads()


if __name__ == "__main__":
    raise SystemExit(main())
