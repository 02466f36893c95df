"""The same initial states through this project, CasADi + CVODES, SciPy (LSODA, solve_ivp) and Numba, at equal accuracy.

    python -m benchmarks.side_by_side [--n 1024] [--t1 10] [--project-solvers accurate,stiff]
                                      [--cvodes-rtols 1e-6,1e-7,1e-8] [--lsoda-subset 32] [--lsoda-rtols 1e-7,1e-8]
                                      [--scipy-subset 8] [--scipy-method RK45] [--numba-dt 1e-5] [--numba-subset N]
                                      [--rounds K] [--out FILE.json]

(a) the project: its Monte-Carlo function `sfftac_jax.montecarlo.run_rollouts` (sharded over every CPU
    device), once per solver tier of --project-solvers; it computes the metrics on the 0.01 s grid, the
    others only final states;
(b) CasADi + SUNDIALS CVODES (benchmarks/model_casadi.py): BDF and Adams, both with Newton iteration and
    CasADi's exact Jacobian, `Function.map` over one thread per core; each at the loosest tolerance of
    --cvodes-rtols (rtol = atol, tried loosest first) that meets the accuracy criterion;
(c) SciPy LSODA (`scipy.integrate.odeint`, the Fortran LSODA) with the Numba-compiled vector field, one state
    at a time, at the loosest of --lsoda-rtols that meets the criterion, on the first --lsoda-subset states;
(d) SciPy: `solve_ivp` over the states one at a time, NumPy vector field (benchmarks/model_numpy.py);
(e) Numba: fixed-step classic RK4, `prange` over the states on every core (benchmarks/model_numba.py).

Steps and right-hand-side calls per rollout come from the solvers' own statistics on the first
--stats-sample states (CVODES: CasADi's `stats()`; LSODA: odeint's `nst`, `nfe`; the project: accepted
steps of `simulate`).

Accuracy is checked, not assumed: every method's final q(t1) is compared with a much finer solve (adaptive
Tsit5 at rtol = atol = --reference-rtol, default 1e-11) of the same states, and the script fails (exit 1,
after writing the JSON) unless every method's max |q(t1) - q_ref(t1)| is at most --tol-final (1e-6 rad).
SciPy is too slow for 1024 rollouts: it runs on the first --scipy-subset states and its time per rollout
is extrapolated to n (the table says so).

--rounds K repeats the project's tiers and the table's accurate CVODES rows once each, back to back, in rounds
2..K, and prints and saves (JSON: rounds) each round's ratio to CVODES: the machine's speed can move between the
table's best-of-repeats, which are minutes apart.

--work-precision FILE.png sweeps instead: every tolerance of --cvodes-rtols and --lsoda-rtols is measured
(the table keeps the loosest accurate one, the JSON's `attempts` hold the others), the project's tiers are
those listed (e.g. accurate,accurate:1e-7,stiff:1e-6,stiff,stiff:1e-8), and the figure plots rollouts per
second against the largest final-state error, one curve per method; a point outside --tol-final is a
point of the curve, not a failure (exit 0).
"""

import argparse
import sys
import time

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sfftac_jax.cli import positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.io import save_figure  # noqa: E402
from sfftac_jax.rosenbrock import AbstractRosenbrock  # noqa: E402
from sfftac_jax.simulate import SolverConfig, _vector_field, as_traced  # noqa: E402

from .common import (  # noqa: E402
    SOLVERS,
    add_common_args,
    check_out,
    final_q,
    float_list,
    rollouts,
    save,
    script,
    script_parser,
    solver_from_args,
    table,
    timed,
)
from .model_numba import lsoda_final_states, rk4_batch  # noqa: E402
from .model_numpy import loop_parameters, solve_ivp_final_states  # noqa: E402

ENGINES = ("queue", "map")


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("side_by_side", __doc__)
    p.add_argument("--n", type=positive_int, default=1024, help="initial states (default 1024)")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--project-solvers", default="accurate,stiff",
                   help="the project's solver tiers, comma-separated, each optionally NAME:RTOL (rtol = atol), "
                        "e.g. accurate,stiff,stiff:1e-7 (default accurate,stiff)")
    p.add_argument("--project-rtol", type=positive_float, default=None,
                   help="rtol = atol of the project's adaptive solves (default: each tier's tolerances)")
    p.add_argument("--chunk", type=positive_int, default=None, help="rollouts per compiled call (default: all n)")
    p.add_argument("--pi", action="store_true",
                   help="PI step-size control (pcoeff 0.4, icoeff 0.3; STIFF's until 2026-12-24) instead of each "
                        "project tier's own (I control for ACCURATE, a damped I control for STIFF)")
    p.add_argument("--engine", choices=ENGINES, default="queue",
                   help="run_rollouts' engine: queue (default) or map (sfftac_jax/montecarlo.py)")
    p.add_argument("--lanes", type=positive_int, default=None,
                   help="rollouts vmapped together per device (default: run_rollouts' choice)")
    p.add_argument("--reference-rtol", type=positive_float, default=1e-11,
                   help="rtol = atol of the reference Tsit5 solve (default 1e-11)")
    p.add_argument("--cvodes-rtols", type=float_list, default=[1e-6, 1e-7, 1e-8],
                   help="CVODES rtol = atol values, tried loosest first (default 1e-6,1e-7,1e-8)")
    p.add_argument("--cvodes-methods", default="bdf,adams", help="CVODES methods (default bdf,adams; Newton iteration)")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="threads of CasADi's map (default: one per core)")
    p.add_argument("--lsoda-rtols", type=float_list, default=[1e-7, 1e-8],
                   help="LSODA rtol = atol values, tried loosest first (default 1e-7,1e-8)")
    p.add_argument("--lsoda-subset", type=positive_int, default=32, help="states run through LSODA (default 32)")
    p.add_argument("--stats-sample", type=positive_int, default=8,
                   help="states whose step and RHS counts are read from the solvers (default 8)")
    p.add_argument("--scipy-subset", type=positive_int, default=8, help="states run through SciPy (default 8)")
    p.add_argument("--scipy-method", default="RK45", choices=("RK45", "DOP853", "LSODA", "Radau", "BDF"),
                   help="solve_ivp method (default RK45, solve_ivp's default)")
    p.add_argument("--scipy-rtol", type=positive_float, default=1e-8, help="rtol = atol of solve_ivp (default 1e-8)")
    p.add_argument("--numba-dt", type=positive_float, default=1e-5, help="RK4 step [s] (default 1e-5)")
    p.add_argument("--numba-subset", type=positive_int, default=None,
                   help="states run through Numba (default all n); its time is extrapolated to n")
    p.add_argument("--work-precision", metavar="FILE.png",
                   help="measure every tolerance of --cvodes-rtols and --lsoda-rtols (not only the loosest accurate "
                        "one) and plot rollouts per second against the final-state error of every row, the project's "
                        "tiers as listed in --project-solvers; a point outside --tol-final is then not a failure")
    p.add_argument("--rounds", type=positive_int, default=1,
                   help="after the table's measurement, rounds 2..ROUNDS run each project tier and each accurate "
                        "CVODES row of the table once more, back to back, and report the ratio to CVODES in each "
                        "round (JSON: rounds), so that a change of the machine's speed between the project's and "
                        "CVODES's repeats shows as the spread of the ratios (default 1: none)")
    p.add_argument("--tol-final", type=positive_float, default=1e-6,
                   help="required max |q(t1) - q_ref(t1)| [rad] (default 1e-6)")
    add_common_args(p, "side_by_side")
    return p


@script
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    n_steps = int(round(args.t1 / args.numba_dt))
    if abs(n_steps * args.numba_dt - args.t1) > 1e-9 * args.t1:
        parser.error(f"--numba-dt {args.numba_dt} does not divide --t1 {args.t1}")
    tiers = [tier_spec(t) for t in args.project_solvers.split(",") if t.strip()]
    if not tiers or None in tiers:
        parser.error(f"--project-solvers {args.project_solvers!r}: give accurate or stiff, each optionally with "
                     ":RTOL (a number > 0), e.g. accurate,stiff,stiff:1e-7")
    methods = [m.strip() for m in args.cvodes_methods.split(",") if m.strip()]
    if any(m not in ("bdf", "adams") for m in methods):
        parser.error(f"--cvodes-methods {args.cvodes_methods!r}: choose from bdf, adams")
    out = check_out(args.out)
    loop = paper_closed_loop()
    x0s = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), args.n))
    n_dev = len(jax.devices())
    threads = args.threads or n_dev
    sample = x0s[: min(args.stats_sample, args.n)]
    rows, finals, attempts = [], [], []

    project_runs = []
    again = []  # per row of the table that the rounds repeat (project tiers, then CVODES): one run -> seconds
    for tier, tier_rtol in tiers:
        solver = solver_from_args(tier, rtol=tier_rtol or args.project_rtol, pi=args.pi)
        runs = [rollouts(args.engine, loop, x0s, args.t1, solver, n_dev, args.chunk, args.lanes, desc=tier)
                for _ in range(args.repeats)]
        project_runs.append(runs[0])
        again.append(lambda solver=solver, tier=tier: rollouts(args.engine, loop, x0s, args.t1, solver, n_dev,
                                                               args.chunk, args.lanes, desc=tier).run_s)
        pi = " PI" if args.pi else ""
        row = _row(f"project {tier} (montecarlo.run_rollouts, engine {args.engine})",
                   f"{type(solver.solver).__name__} rtol={solver.rtol:g} atol={solver.atol:g}{pi}, "
                   f"{n_dev} devices, lanes={runs[0].lanes}", args.n, args.n, [r.run_s for r in runs],
                   min(r.compile_s for r in runs))
        row.update(_project_stats(loop, sample, args.t1, solver))
        rows.append(row)
        finals.append(final_q(runs[0].metrics, args.t1))

    reference_solver = SolverConfig(diffrax.Tsit5(), rtol=args.reference_rtol, atol=args.reference_rtol, dt=1e-4,
                                    max_steps=4_000_000)
    reference = rollouts(args.engine, loop, x0s, args.t1, reference_solver, n_dev, args.chunk, args.lanes,
                         desc="reference")
    reference_s = reference.run_s
    q_ref = final_q(reference.metrics, args.t1)
    ok = reference.metrics["success"].copy()
    for run in project_runs:
        ok &= run.metrics["success"]
    if not np.all(ok):
        print(f"error: the project or reference rollout failed from initial state(s) {np.flatnonzero(~ok).tolist()}; "
              "nothing written", file=sys.stderr)
        return 2

    def error_of(q, n):
        return np.abs(q[:, :2] - q_ref[:n]).max(axis=1)

    def keep(row, y, err, tightest: bool, chosen: bool) -> bool:
        """Tolerances are tried loosest first: the first within --tol-final (or the tightest) is the table's row,
        every other one measured an attempt. Whether a row is chosen now."""
        if not chosen and (err.max() <= args.tol_final or tightest):
            rows.append(row)
            finals.append(y)
            return True
        attempts.append({**row, "max_final_error": float(err.max())})
        return chosen

    P = loop_parameters(loop)
    X = np.hstack([x0s, np.zeros((args.n, 3))])
    from .model_casadi import cvodes_final_states, cvodes_stats

    for method in methods:
        chosen = False
        for rtol in sorted(args.cvodes_rtols, reverse=True):
            times, y = timed(lambda m=method, r=rtol: cvodes_final_states(x0s, P, args.t1, threads, method=m, rtol=r),
                             args.repeats)
            row = _row(f"CasADi + CVODES {method.upper()}", f"Newton, rtol=atol={rtol:g}, map over {threads} threads",
                       args.n, args.n, times, 0.0)
            row.update(cvodes_stats(sample, P, args.t1, method=method, rtol=rtol))
            was_chosen = chosen
            chosen = keep(row, y, error_of(y, args.n), rtol == min(args.cvodes_rtols), chosen)
            if chosen and not was_chosen:
                again.append(lambda m=method, r=rtol: timed(
                    lambda: cvodes_final_states(x0s, P, args.t1, threads, method=m, rtol=r), 1)[0][0])
            if chosen and not args.work_precision:
                break

    n_lsoda = min(args.lsoda_subset, args.n)
    lsoda_final_states(X[:1], P, 0.01)  # load the compiled vector field from Numba's cache before timing
    chosen = False
    for rtol in sorted(args.lsoda_rtols, reverse=True):
        start = time.perf_counter()
        y, nst, nfe, nje = lsoda_final_states(X[:n_lsoda], P, args.t1, rtol=rtol, atol=rtol)
        row = _row("SciPy LSODA (odeint), Numba RHS, loop (1 core)", f"rtol=atol={rtol:g}", n_lsoda, args.n,
                   [time.perf_counter() - start], 0.0)
        row.update(steps_per_rollout=float(nst.mean()), rhs_per_rollout=float(nfe.mean()),
                   jacobians_per_rollout=float(nje.mean()))
        chosen = keep(row, y, error_of(y, n_lsoda), rtol == min(args.lsoda_rtols), chosen)
        if chosen and not args.work_precision:
            break

    n_numba = min(args.numba_subset or args.n, args.n)
    start = time.perf_counter()
    rk4_batch(X[:1], P, args.numba_dt, 1)  # compile (or load Numba's cache)
    numba_compile_s = time.perf_counter() - start
    times, y_numba = timed(lambda: rk4_batch(X[:n_numba], P, args.t1, n_steps), args.repeats)
    row = _row("numba RK4 (prange)", f"dt={args.numba_dt:g}, {numba_threads()} threads", n_numba, args.n,
               times, numba_compile_s)
    row.update(steps_per_rollout=float(n_steps), rhs_per_rollout=4.0 * n_steps)
    rows.append(row)
    finals.append(y_numba)

    n_scipy = min(args.scipy_subset, args.n)
    start = time.perf_counter()
    y_scipy, nfev = solve_ivp_final_states(x0s[:n_scipy], P, args.t1, method=args.scipy_method,
                                           rtol=args.scipy_rtol, atol=args.scipy_rtol)
    row = _row("scipy solve_ivp loop", f"{args.scipy_method} rtol=atol={args.scipy_rtol:g}", n_scipy, args.n,
               [time.perf_counter() - start], 0.0)
    row.update(rhs_per_rollout=float(nfev.mean()))
    rows.append(row)
    finals.append(y_scipy)

    for row, q in zip(rows, finals, strict=True):
        err = error_of(q, row["states_run"])
        row["max_final_error"] = float(err.max())
        row["final_errors"] = err
        row["accurate"] = bool(err.max() <= args.tol_final)
    cvodes = [r for r in rows if r["method"].startswith("CasADi") and r["accurate"]]
    peak = max((r["rollouts_per_s"] for r in cvodes), default=None)
    for row in rows:
        row["project_speedup"] = rows[0]["rollouts_per_s"] / row["rollouts_per_s"]
        row["x_cvodes"] = row["rollouts_per_s"] / peak if peak else None

    repeated = [r for r in rows if r["method"].startswith(("project ", "CasADi"))]  # the rows `again` runs
    rounds = interleaved_rounds(args.rounds, repeated, again, args.n)
    print(table(rows, [("method", "method", ""), ("setting", "setting", ""), ("states_run", "states", "d"),
                       ("best_s", "run s", ".2f"), ("extrapolated_s", f"s for {args.n}", ".1f"),
                       ("rollouts_per_s", "rollouts/s", ".2f"), ("steps_per_rollout", "steps", ".0f"),
                       ("rhs_per_rollout", "RHS", ".0f"), ("max_final_error", "max |dq(t1)|", ".1e"),
                       ("accurate", "<= tol", ""), ("x_cvodes", "x CVODES", ".2f")]))
    print(f"reference ({reference_solver.rtol:g}) took {reference_s:.1f} s; times for subsets are extrapolated per "
          f"rollout to n = {args.n}; steps and RHS calls: mean over the first {len(sample)} states (project: "
          "accepted steps; LSODA, RK4, solve_ivp: over the states they ran)")
    for row in rows[: len(tiers)] if rounds else ():
        ratios = [row["x_cvodes"]] + [r["x_cvodes"][_label(row)] for r in rounds]
        print(f"{_label(row)}: x CVODES in rounds 1..{args.rounds}: {', '.join(f'{x:.2f}' for x in ratios)} "
              f"(min {min(ratios):.2f}, median {float(np.median(ratios)):.2f})")
    accurate = all(r["accurate"] for r in rows)
    config = {k: v for k, v in vars(args).items() if k != "out"}
    save(out, "side_by_side", config, rows, reference={"rtol": args.reference_rtol, "seconds": reference_s},
         attempts=attempts, accuracy_met=accurate, x0=x0s, rounds=rounds)
    if args.work_precision:
        save_figure(work_precision_figure(rows + attempts, args.tol_final, args.n, args.t1), args.work_precision)
        print(f"wrote {args.work_precision}")
        missed = [f"{r['method']} ({r['setting']})" for r in rows if not r["accurate"]]
        if missed:
            print(f"outside {args.tol_final:g} rad (a point of the sweep, not a failure): {'; '.join(missed)}")
        return 0
    if not accurate:
        failed = ", ".join(r["method"] for r in rows if not r["accurate"])
        print(f"ACCURACY NOT MET (> {args.tol_final:g} rad): {failed}")
        return 1
    return 0


def _label(row: dict) -> str:
    return f"{row['method']} ({row['setting']})"


def interleaved_rounds(k: int, rows: list[dict], again: list, n: int) -> list[dict]:
    """Rounds 2..k: each of `rows` (the project's tiers, then the table's accurate CVODES rows) run once more by
    its entry of `again` (one run -> wall seconds), back to back, and its rollouts per second and ratio to the
    fastest CVODES row of the same round. Why: the table's rows are best-of-repeats taken minutes apart, and this
    machine's speed moves within minutes; a ratio of runs seconds apart is the measure of the one against the
    other, and the rounds' spread says how far a single run can be trusted."""
    cvodes = [_label(r) for r in rows if r["method"].startswith("CasADi") and r["accurate"]]
    if k <= 1 or not cvodes:
        return []
    out = []
    for i in tqdm(range(2, k + 1), desc="rounds", unit="round"):
        rates = {_label(row): n / run_once() for row, run_once in zip(rows, again, strict=True)}
        peak = max(rates[label] for label in cvodes)
        out.append({"round": i, "rollouts_per_s": rates, "x_cvodes": {lb: v / peak for lb, v in rates.items()}})
    return out


def family(row: dict) -> str:
    """The curve a row belongs to in the work-precision figure: the method without its tolerance."""
    method = row["method"]
    if method.startswith("project "):
        return f"project {method.split()[1].upper()} ({row['setting'].split()[0]})"
    return method


def work_precision_figure(rows: list[dict], tol: float, n: int, t1: float) -> Figure:
    """Rollouts per second against the largest final-state error, one curve per method over its tolerances."""
    fig = Figure(figsize=(8, 5.5), layout="constrained")
    ax = fig.subplots()
    curves: dict[str, list[dict]] = {}
    for r in rows:
        if r.get("max_final_error") is not None and r.get("rollouts_per_s"):
            curves.setdefault(family(r), []).append(r)
    for name, points in curves.items():
        points.sort(key=lambda r: r["max_final_error"])
        err = [max(r["max_final_error"], 1e-12) for r in points]
        ax.plot(err, [r["rollouts_per_s"] for r in points], marker="o", label=name)
    ax.axvline(tol, color="0.4", linestyle="--", linewidth=1)
    ax.text(tol, ax.get_ylim()[0], f" {tol:g} rad", color="0.3", fontsize=8, va="bottom")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("max over states of |q(t1) - q_ref(t1)| [rad]")
    ax.set_ylabel("rollouts per second (two cores)")
    ax.set_title(f"work-precision: {n} states of the default distribution, paper gains, {t1:g} s")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return fig


def tier_spec(text: str):
    """'stiff' -> ('stiff', None); 'stiff:1e-7' -> ('stiff', 1e-7); None if malformed."""
    name, _, tol = text.strip().partition(":")
    if name not in SOLVERS or not SOLVERS[name].adaptive:
        return None
    if not tol:
        return name, None
    try:
        value = float(tol)
    except ValueError:
        return None
    return (name, value) if np.isfinite(value) and value > 0 else None


def _project_stats(loop, x0s, t1, solver) -> dict:
    """Steps (accepted, and attempted) and vector-field calls per rollout of the project's solve, from diffrax's
    own statistics one state at a time. A Tsit5 step calls the vector field 6 times (FSAL); a Rosenbrock step
    s - 1 times plus one forward-mode Jacobian (n + 1 tangents, whose primal is the first stage)."""
    stats = [_solve_stats(loop, jnp.asarray(x0), t1, solver) for x0 in x0s]
    accepted = np.array([int(a) for a, _ in stats])
    attempted = np.array([int(b) for _, b in stats])
    rosenbrock = isinstance(solver.solver, AbstractRosenbrock)
    per_step = len(solver.solver.tableau.c) - 1 if rosenbrock else 6
    row = {"steps_per_rollout": float(accepted.mean()), "attempted_steps_per_rollout": float(attempted.mean()),
           "rhs_per_rollout": float(per_step * attempted.mean()), "steps": accepted.tolist()}
    if rosenbrock:
        row["jacobians_per_rollout"] = float(attempted.mean())
    return row


@eqx.filter_jit
def _solve_stats(loop, x0, t1, solver):
    sol = diffrax.diffeqsolve(diffrax.ODETerm(_vector_field), solver.solver_for(loop), 0.0, t1, solver.dt,
                              loop.initial_state(x0), args=as_traced(loop),
                              stepsize_controller=solver.stepsize_controller(), max_steps=solver.max_steps,
                              saveat=diffrax.SaveAt(t1=True))
    return sol.stats["num_accepted_steps"], sol.stats["num_steps"]


def _row(method, setting, states_run, n, times, compile_s) -> dict:
    best = min(times)
    return {"method": method, "setting": setting, "states_run": states_run, "run_s": times, "best_s": best,
            "compile_s": compile_s, "rollouts_per_s": states_run / best, "extrapolated_s": best * n / states_run}


def numba_threads() -> int:
    import numba

    return numba.get_num_threads()


if __name__ == "__main__":
    raise SystemExit(main())
