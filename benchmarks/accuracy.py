"""Final-state error against wall time for every solver and step choice considered, to choose the defaults.

    python -m benchmarks.accuracy [--configs tsit5:1e-8,rk4:1e-5,...] [--hard 3] [--pool 32] [--t1 10]
                                  [--reference dopri8:1e-12] [--out FILE.json]

A config is SOLVER:VALUE: for the adaptive solvers tsit5, dopri5, dopri8, bosh3 and kvaerno5
(implicit), and tsit5-pi, bosh3-pi (with the PI step-size controller pcoeff = 0.4, icoeff = 0.3),
VALUE is rtol = atol; 'accurate' and 'fast' are the library's ACCURATE and FAST, 'accurate-pi'
ACCURATE with the PI controller;
for rk4 (fixed step) it is the step dt [s]. States: the paper's two cases and the --hard states that
took the most ACCURATE steps among --pool draws from the Monte-Carlo default distribution. Each
config is one `sfftac_jax.simulate` rollout per state (batch 1: timings here are per rollout, not
vmapped); its error is max_i |q_i(t1) - q_ref,i(t1)| against the --reference solve, and, for
information, the same maximum over the whole 0.01 s grid. A config is acceptable when its final-state
error is at most --tol-final (1e-6 rad) on every state; the recommendation is the acceptable config
with the least total wall time, and, for vmapped batches, the one with the least "lockstep" time
(max steps x states x seconds per step: a vmapped adaptive solve runs as many iterations as its
slowest rollout); and the fastest one whose error stays within the tolerance on the whole grid.
"""

import argparse
import sys

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import diffrax  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sfftac_jax import PAPER_CASES  # noqa: E402
from sfftac_jax.cli import int_type, positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.simulate import ACCURATE, RK4, SolverConfig, simulate  # noqa: E402

from .common import PI, add_common_args, check_out, horizon, save, script, script_parser, solver_from_args, table, timed  # noqa: E402

ADAPTIVE = {"tsit5": diffrax.Tsit5, "tsit5-pi": diffrax.Tsit5, "dopri5": diffrax.Dopri5, "dopri8": diffrax.Dopri8,
            "bosh3": diffrax.Bosh3, "bosh3-pi": diffrax.Bosh3, "kvaerno5": diffrax.Kvaerno5}
DEFAULT_CONFIGS = ("accurate,accurate-pi,fast,tsit5:1e-6,tsit5:1e-7,tsit5:1e-8,tsit5:1e-9,tsit5:1e-10,tsit5-pi:1e-8,"
                   "tsit5-pi:1e-9,dopri5:1e-9,dopri8:1e-9,bosh3-pi:1e-7,kvaerno5:1e-6,kvaerno5:1e-8,rk4:1e-5,rk4:5e-6")


def solver_config(spec: str, t1: float) -> SolverConfig:
    """'tsit5:1e-8' (or 'accurate', 'accurate-pi', 'fast': the library's configs) -> SolverConfig; raises
    argparse.ArgumentTypeError on a bad spec."""
    if spec in ("accurate", "accurate-pi", "fast"):
        return solver_from_args(spec.removesuffix("-pi"), pi=spec.endswith("-pi"))
    name, _, value = spec.partition(":")
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"config {spec!r}: expected SOLVER:NUMBER") from None
    if not (x > 0 and np.isfinite(x)):
        raise argparse.ArgumentTypeError(f"config {spec!r}: the number must be finite and > 0")
    if name == "rk4":
        n = int(round(t1 / x))
        if n < 1 or abs(n * x - t1) > 1e-9 * t1:
            raise argparse.ArgumentTypeError(f"config {spec!r}: dt must divide t1 = {t1}")
        return SolverConfig(solver=RK4(), dt=x, max_steps=n + 10)
    if name not in ADAPTIVE:
        raise argparse.ArgumentTypeError(f"config {spec!r}: solver must be one of rk4, {', '.join(ADAPTIVE)}")
    extra = PI if name.endswith("-pi") else {}
    return SolverConfig(solver=ADAPTIVE[name](), rtol=x, atol=x, dt=1e-4, max_steps=4_000_000, **extra)


def spec_list(text: str) -> list[str]:
    """'tsit5:1e-8,rk4:1e-5' -> the specs (checked against t1 in main)."""
    specs = [s.strip() for s in text.split(",") if s.strip()]
    if not specs:
        raise argparse.ArgumentTypeError("give at least one SOLVER:VALUE")
    return specs


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("accuracy", __doc__)
    p.add_argument("--configs", type=spec_list, default=DEFAULT_CONFIGS.split(","), metavar="S:V,S:V,...",
                   help=f"solver configs (default {DEFAULT_CONFIGS})")
    p.add_argument("--reference", default="dopri8:1e-12", help="the much finer solve (default dopri8:1e-12)")
    p.add_argument("--t1", type=horizon, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--hard", type=int_type(0, 1000), default=3,
                   help="hard random states added to the paper cases (default 3)")
    p.add_argument("--pool", type=positive_int, default=32, help="draws the hard states are chosen from (default 32)")
    p.add_argument("--tol-final", type=positive_float, default=1e-6, help="acceptable final error [rad] (1e-6)")
    add_common_args(p, "accuracy")
    return p


def pick_states(loop, seed: int, pool: int, hard: int, t1: float) -> tuple[dict, list[int]]:
    """{name: x0}: the paper cases and the `hard` draws with the most ACCURATE steps; and the pool's step counts."""
    states = {f"case{k}": np.array(v) for k, v in PAPER_CASES.items()}
    if hard <= 0:
        return states, []
    draws = np.asarray(sample_initial_states(jax.random.PRNGKey(seed), pool))
    steps = [int(simulate(loop, x0, t1).num_steps) for x0 in tqdm(draws, desc="choosing hard states", unit="state")]
    for i in np.argsort(steps)[::-1][:hard]:
        states[f"draw{int(i)}"] = draws[i]
    return states, steps


@script
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        configs = {s: solver_config(s, args.t1) for s in args.configs}
        reference = solver_config(args.reference, args.t1)
    except argparse.ArgumentTypeError as e:
        parser.error(str(e))
    out = check_out(args.out)
    loop = paper_closed_loop()
    states, pool_steps = pick_states(loop, args.seed, args.pool, args.hard, args.t1)

    refs = {}
    for name, x0 in tqdm(states.items(), desc="reference", unit="state"):
        traj = simulate(loop, x0, args.t1, solver=reference)
        if not bool(traj.success):
            print(f"error: the reference solve ({args.reference}) failed from {name}; nothing written", file=sys.stderr)
            return 2
        refs[name] = np.asarray(traj.q)

    rows = []
    for spec, cfg in tqdm(configs.items(), desc="configs", unit="config"):
        for name, x0 in states.items():
            simulate(loop, x0, args.t1, solver=cfg).q.block_until_ready()  # compile once per config
            times, traj = timed(lambda cfg=cfg, x0=x0: simulate(loop, x0, args.t1, solver=cfg), args.repeats)
            q = np.asarray(traj.q)
            dq = np.abs(q - refs[name]).max(axis=1) if bool(traj.success) else np.full(q.shape[0], np.inf)
            rows.append({"config": spec, "state": name, "x0": x0, "run_s": times, "best_s": min(times),
                         "steps": int(traj.num_steps), "success": bool(traj.success),
                         "final_error": float(dq[-1]), "max_grid_error": float(dq.max())})

    summary = []
    for spec in configs:
        mine = [r for r in rows if r["config"] == spec]
        total_s = sum(r["best_s"] for r in mine)
        steps = [r["steps"] for r in mine]
        summary.append({
            "config": spec, "total_s": total_s, "max_steps": max(steps),
            # A vmapped adaptive batch runs max_steps iterations for every lane, at this config's cost per step.
            "lockstep_s": max(steps) * len(steps) * total_s / sum(steps),
            "max_final_error": max(r["final_error"] for r in mine),
            "max_grid_error": max(r["max_grid_error"] for r in mine),
        })
        summary[-1]["acceptable"] = summary[-1]["max_final_error"] <= args.tol_final
        summary[-1]["acceptable_on_grid"] = summary[-1]["max_grid_error"] <= args.tol_final

    def fastest(key, criterion):
        ok = [s for s in summary if s[criterion]]
        return min(ok, key=lambda s: s[key])["config"] if ok else None

    recommendation = {
        "fastest_per_rollout": fastest("total_s", "acceptable"),
        "fastest_in_lockstep": fastest("lockstep_s", "acceptable"),
        "fastest_per_rollout_on_grid": fastest("total_s", "acceptable_on_grid"),
    }

    print(table(rows, [("config", "config", ""), ("state", "state", ""), ("steps", "steps", "d"),
                       ("best_s", "s", ".3f"), ("final_error", "|dq(t1)|", ".1e"),
                       ("max_grid_error", "max |dq(t)|", ".1e")]))
    print()
    print(table(summary, [("config", "config", ""), ("total_s", "total s", ".2f"), ("max_steps", "max steps", "d"),
                          ("lockstep_s", "lockstep s", ".2f"), ("max_final_error", "max |dq(t1)|", ".1e"),
                          ("max_grid_error", "max |dq(t)|", ".1e"), ("acceptable", f"t1 <= {args.tol_final:g}", ""),
                          ("acceptable_on_grid", "grid <=", "")]))
    print(f"fastest with |dq(t1)| <= {args.tol_final:g}: {recommendation['fastest_per_rollout']} per rollout, "
          f"{recommendation['fastest_in_lockstep']} in a vmapped batch; with |dq(t)| <= {args.tol_final:g} on the "
          f"whole grid: {recommendation['fastest_per_rollout_on_grid']}. Current ACCURATE: "
          f"{type(ACCURATE.solver).__name__} rtol={ACCURATE.rtol:g} atol={ACCURATE.atol:g}")
    config = {k: v for k, v in vars(args).items() if k != "out"}
    save(out, "accuracy", config, rows, summary=summary, recommendation=recommendation, pool_steps=pool_steps,
         states={k: v for k, v in states.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
