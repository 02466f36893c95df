"""`python -m tuning.optimize_gains --out DIR`: tune SFFTAC's gains through the differentiable rollout.

Each iteration draws a batch of initial states from the Monte-Carlo default distribution (plus
the paper's two cases), takes forward-mode gradients of the tracking cost through the diffrax
solve (`tuning.objective`) and updates an unconstrained theta (`tuning.params`) with Adam, or
runs one CMA-ES generation on the same batch (`--method cmaes`). Every `--eval-every` iterations
the iterate is scored on a held-out set with its own seed, with the ACCURATE solve over 10 s;
DIR/gains.json always holds the best gains so far on that held-out cost.

Writes in DIR (atomically, through sfftac_jax.io): gains.json, history.csv, report.json,
tuning_cost.png, tuning_tracking.png, tuning_settling.png and checkpoint.pkl. docs/tuning.md
describes the cost, the gradient hazard and how it is handled, and every file.
"""

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sfftac_jax import PAPER_CASES  # noqa: E402
from sfftac_jax.cli import UsageError, positive_float, positive_int, run_reporting_errors  # noqa: E402
from sfftac_jax.gains import SFFTACGains, gains_to_dict, load_gains  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.io import prepare_out_dir, save_figure, write_json, write_text  # noqa: E402
from sfftac_jax.metrics import TOL  # noqa: E402
from sfftac_jax.simulate import ACCURATE, SAVE_DT, save_grid  # noqa: E402

from . import checkpoint, figures, heldout  # noqa: E402
from .methods import make_method  # noqa: E402
from .objective import CostWeights  # noqa: E402
from .params import VARPI2_FLOOR, Reparam, parse_freeze  # noqa: E402

HISTORY_COLUMNS = (
    "iteration",
    "train_cost",
    "heldout_cost",
    "best_heldout_cost",
    "grad_norm",
    "n_dropped",
    "rollouts",
    "wall_s",
)
"""history.csv: one row per iteration (row 0 = the starting point). train_cost: the batch cost of
the iterate the iteration started from; heldout_cost: of the iterate it ended with (empty when
not evaluated); grad_norm: empty for CMA-ES; n_dropped: states whose gradient was dropped (adam)
or candidates penalised (cmaes); rollouts: training rollouts used so far (held-out ones not
counted); wall_s: seconds since the run started, compiles and held-out evaluations included."""


def nonnegative_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (x >= 0 and math.isfinite(x)):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return x


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tuning.optimize_gains",
        description=(
            "Tune SFFTAC's gains (k1..k3, lambda1..3, gamma1, gamma2, c1..c4, varpi2) by forward-mode "
            "gradients through the diffrax rollout (Adam) or by CMA-ES, on batches of random initial "
            "states plus the paper's two cases, with best-so-far selection on a held-out set. Writes "
            "DIR/gains.json, history.csv, report.json, three figures and checkpoint.pkl (docs/tuning.md)."
        ),
    )
    p.add_argument("--out", metavar="DIR", help="output folder (created if missing; with --resume: that one)")
    p.add_argument("--iters", type=positive_int, default=40, help="iterations in total (default 40)")
    p.add_argument("--batch", type=positive_int, default=6, help="random states per iteration, plus the 2 paper cases")
    p.add_argument("--lr", type=positive_float, default=0.15, help="Adam step size on the log-scale theta (0.15)")
    p.add_argument("--method", choices=("adam", "cmaes"), default="adam", help="default adam; cmaes needs [bench]")
    p.add_argument("--sigma0", type=positive_float, default=0.3, help="CMA-ES initial step in theta (default 0.3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training batches (default 0)")
    p.add_argument("--init", metavar="FILE.json", help="starting gains, docs/metrics.md format (default: the paper's)")
    p.add_argument("--freeze", metavar="KEYS", help="comma-separated gains held at their start value, e.g. k1,lambda1")
    p.add_argument("--resume", metavar="DIR", help="continue the checkpoint in DIR (same options; --iters may grow)")
    g = p.add_argument_group("cost (docs/tuning.md)")
    g.add_argument("--horizon", type=positive_float, default=3.0, help="training horizon [s], multiple of 0.01 (3)")
    g.add_argument("--w-time", type=nonnegative_float, default=0.1, help="weight of ITAE = int t err dt (0.1)")
    g.add_argument("--w-band", type=nonnegative_float, default=1.0, help="weight of the seconds outside 0.01 rad (1)")
    g.add_argument("--w-effort", type=nonnegative_float, default=0.0, help="weight of int |u/u_max|^2 dt / n (0)")
    g.add_argument("--w-chatter", type=nonnegative_float, default=0.0, help="weight of sum |du/u_max|^2 / n (0)")
    g.add_argument(
        "--varpi2-floor", type=positive_float, default=VARPI2_FLOOR, help=f"lower bound on varpi2 ({VARPI2_FLOOR:g})"
    )
    h = p.add_argument_group("held-out set")
    h.add_argument("--heldout", type=positive_int, default=64, help="held-out initial states (default 64)")
    h.add_argument("--heldout-seed", type=int, default=1000, help="their seed, distinct from --seed's (1000)")
    h.add_argument("--heldout-t1", type=positive_float, default=heldout.HELDOUT_T1, help="their horizon [s] (10)")
    h.add_argument("--eval-every", type=positive_int, default=5, help="held-out evaluation period, iterations (5)")
    h.add_argument("--checkpoint-every", type=positive_int, default=5, help="checkpoint period, iterations (5)")
    return p


def configuration(args: argparse.Namespace, init: SFFTACGains, free: tuple[str, ...]) -> dict:
    """Every option that changes the result (what --resume must match); --iters may change."""
    config = {
        "method": args.method,
        "batch": args.batch,
        "seed": args.seed,
        "init": gains_to_dict(init),
        "free": list(free),
        "horizon": args.horizon,
        "w_time": args.w_time,
        "w_band": args.w_band,
        "w_effort": args.w_effort,
        "w_chatter": args.w_chatter,
        "varpi2_floor": args.varpi2_floor,
        "heldout": args.heldout,
        "heldout_seed": args.heldout_seed,
        "heldout_t1": args.heldout_t1,
        "eval_every": args.eval_every,
    }
    config["lr" if args.method == "adam" else "sigma0"] = args.lr if args.method == "adam" else args.sigma0
    return config


def training_batch(seed: int, iteration: int, n: int) -> np.ndarray:
    """Iteration k's states: n from the default distribution (key fold_in(PRNGKey(seed), k)) + the paper cases."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), iteration)
    paper = np.asarray([PAPER_CASES[c] for c in sorted(PAPER_CASES)], dtype=np.float64)
    return np.concatenate([np.asarray(sample_initial_states(key, n)), paper])


def history_csv(rows: list[dict]) -> str:
    """The rows as CSV; None is an empty field, floats keep 10 significant digits ('inf' if infinite)."""

    def field(v):
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.10g}"
        return str(v)

    lines = [",".join(HISTORY_COLUMNS)] + [",".join(field(r[c]) for c in HISTORY_COLUMNS) for r in rows]
    return "\n".join(lines) + "\n"


class Evaluator:
    """Held-out (+ paper cases) evaluation of a gains point with the ACCURATE solve."""

    def __init__(self, x_eval: np.ndarray, t1: float, weights: CostWeights):
        self.x_eval, self.t1, self.weights = x_eval, t1, weights
        self.t = save_grid(t1, SAVE_DT)

    def __call__(self, gains: SFFTACGains, controller: str = "sfftac") -> dict:
        metrics, traces = heldout.split_paper_cases(heldout.evaluate(gains, self.x_eval, self.t1, controller))
        stats = heldout.statistics(metrics, self.weights, self.t1)
        return {"cost": stats["heldout_cost"], "stats": stats, "settle": metrics["settle_time"], "traces": traces}


def targets(before: dict, after: dict, nsftsmc: dict, u_max: float) -> dict:
    """The issue's four targets on the held-out set, each with its numbers and whether it is met."""
    reduction = 1.0 - after["mean_ise"] / before["mean_ise"]
    peak = max(after["peak_abs_u"])
    return {
        "mean_ise_reduction_at_least_25pct": {"reduction": reduction, "met": bool(reduction >= 0.25)},
        "steady_state_error_lower": {
            "before": before["steady_state_error"],
            "after": after["steady_state_error"],
            "met": bool(after["steady_state_error"] < before["steady_state_error"]),
        },
        "peak_abs_u_within_u_max": {"peak_abs_u": peak, "u_max": u_max, "met": bool(peak <= u_max)},
        "settle_time_p95_no_worse_than_nsftsmc": {
            "after": after["settle_time_p95"],
            "nsftsmc": nsftsmc["settle_time_p95"],
            "met": bool(after["settle_time_p95"] <= nsftsmc["settle_time_p95"]),
        },
    }


def check_inputs(args: argparse.Namespace):
    """Everything that can be wrong with the command line, before anything is written."""
    init = SFFTACGains() if args.init is None else load_gains(args.init)
    free = parse_freeze(args.freeze)
    for flag, t1 in (("--horizon", args.horizon), ("--heldout-t1", args.heldout_t1)):
        try:
            save_grid(t1, SAVE_DT)
        except ValueError as e:
            raise UsageError(f"{flag}: {e}") from None
    method = make_method(args.method, args.lr, args.sigma0)
    config = configuration(args, init, free)
    state = None
    if args.resume is not None:
        if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
            raise UsageError(f"--out {args.out!r} differs from --resume {args.resume!r}; a resumed run writes there")
        state = checkpoint.load(Path(args.resume), config)
        if state["iteration"] > args.iters:
            raise UsageError(f"--iters {args.iters} is below the checkpoint's iteration {state['iteration']}")
        out_arg = args.resume
    elif args.out is None:
        raise UsageError("--out DIR is required (or --resume DIR)")
    else:
        out_arg = args.out
    return init, free, method, config, state, out_arg


def run(args: argparse.Namespace) -> int:
    init, free, method, config, state, out_arg = check_inputs(args)
    out = prepare_out_dir(out_arg)
    t_start = time.perf_counter()
    weights = CostWeights(args.w_time, args.w_band, args.w_effort, args.w_chatter)
    reparam = Reparam(init, free, args.varpi2_floor)
    x_eval = heldout.with_paper_cases(heldout.heldout_states(args.heldout_seed, args.heldout))
    evaluate = Evaluator(x_eval, args.heldout_t1, weights)
    say = tqdm.write

    if state is None:
        write_json(out / "gains.json", gains_to_dict(init))  # valid best-so-far from the start
        say(f"evaluating the starting gains on {args.heldout} held-out states (ACCURATE, {args.heldout_t1:g} s) ...")
        before = evaluate(init)
        theta = reparam.start()
        start = evaluate(reparam.to_gains(theta))
        best = {"iteration": None, "gains": gains_to_dict(init), **before}
        if start["cost"] < before["cost"]:
            best = {"iteration": 0, "gains": gains_to_dict(reparam.to_gains(theta)), **start}
            write_json(out / "gains.json", best["gains"])
        state = {
            "config": config,
            "iteration": 0,
            "theta": theta,
            "opt_state": method.init(theta, args.seed),
            "before": before,
            "best": best,
            "history": [_row(0, None, start["cost"], best["cost"], None, None, 0, time.perf_counter() - t_start)],
            "rollouts": 0,
            "wall_s": 0.0,
        }
        write_text(out / "history.csv", history_csv(state["history"]))
        checkpoint.save(out, _with_wall(state, t_start))
    else:
        say(f"resuming {out} at iteration {state['iteration']}")
    wall0 = state["wall_s"]

    bar = tqdm(total=args.iters, initial=state["iteration"], desc=f"tuning ({args.method})", unit="it")
    try:
        for k in range(state["iteration"] + 1, args.iters + 1):
            x0s = training_batch(args.seed, k, args.batch)
            step = method.step(state["theta"], state["opt_state"], reparam, x0s, args.horizon, weights)
            best, held = state["best"], None
            if k % args.eval_every == 0 or k == args.iters:
                ev = evaluate(reparam.to_gains(step.theta))
                held = ev["cost"]
                if held < best["cost"]:
                    best = {"iteration": k, "gains": gains_to_dict(reparam.to_gains(step.theta)), **ev}
                    write_json(out / "gains.json", best["gains"])
            rollouts = state["rollouts"] + step.rollouts
            wall = wall0 + time.perf_counter() - t_start
            row = _row(k, step.train_cost, held, best["cost"], step.grad_norm, step.n_dropped, rollouts, wall)
            # Commit the iteration in one assignment, so an interrupt leaves a consistent state.
            state = dict(
                state, iteration=k, theta=step.theta, opt_state=step.opt_state, best=best,
                history=state["history"] + [row], rollouts=rollouts,
            )  # fmt: skip
            write_text(out / "history.csv", history_csv(state["history"]))
            if k % args.checkpoint_every == 0 or k == args.iters:
                checkpoint.save(out, dict(state, wall_s=wall))
            bar.update(1)
            bar.set_postfix(train=f"{step.train_cost:.4g}", heldout=f"{best['cost']:.4g}(best)")
    except KeyboardInterrupt:
        bar.close()
        checkpoint.save(out, dict(state, wall_s=wall0 + time.perf_counter() - t_start))
        write_text(out / "history.csv", history_csv(state["history"]))
        say(f"interrupted after iteration {state['iteration']}: {out / 'gains.json'} holds the best gains so far; "
            f"continue with --resume {out}")  # fmt: skip
        raise
    bar.close()

    say("evaluating NSFTSMC (paper parameters) on the held-out set ...")
    nsftsmc = evaluate(init, controller="nsftsmc")
    wall = wall0 + time.perf_counter() - t_start
    write_outputs(out, args, state, nsftsmc, evaluate.t, float(init.u_max), wall)
    checkpoint.save(out, dict(state, wall_s=wall))
    _print_summary(out, state, nsftsmc)
    return 0


def _row(k, train, held, best, grad_norm, n_dropped, rollouts, wall) -> dict:
    values = (k, train, held, best, grad_norm, n_dropped, rollouts, wall)
    return dict(zip(HISTORY_COLUMNS, values, strict=True))


def _with_wall(state: dict, t_start: float) -> dict:
    return dict(state, wall_s=state["wall_s"] + time.perf_counter() - t_start)


def write_outputs(out: Path, args, state: dict, nsftsmc: dict, t: np.ndarray, u_max: float, wall: float) -> None:
    """report.json and the three figures (gains.json and history.csv are kept current by the loop)."""
    before, best = state["before"], state["best"]
    report = {
        "method": args.method,
        "iterations": state["iteration"],
        "rollouts": state["rollouts"],
        "wall_s": wall,
        "config": state["config"],
        "heldout": {
            "n": args.heldout,
            "seed": args.heldout_seed,
            "t1": args.heldout_t1,
            "tol": TOL,
            "solver": f"ACCURATE ({type(ACCURATE.solver).__name__}, rtol {ACCURATE.rtol:g}, atol {ACCURATE.atol:g})",
            "distribution": "q(0) uniform in [-pi, pi]^2, qd(0) uniform in [-1, 1]^2",
        },
        "before": {"gains": dict(state["config"]["init"]), **before["stats"]},
        "after": {"gains": best["gains"], "best_iteration": best["iteration"], **best["stats"]},
        "nsftsmc": {"parameters": "the paper's (eq. 58-59), same u_max", **nsftsmc["stats"]},
        "targets": targets(before["stats"], best["stats"], nsftsmc["stats"], u_max),
    }
    write_json(out / "report.json", report)
    history = state["history"]
    fig = figures.cost_curves(history, before["cost"], args.horizon, args.heldout_t1)
    save_figure(fig, out / figures.FILENAMES[0])
    traces = {"before": before["traces"], "after": best["traces"], "nsftsmc": nsftsmc["traces"]}
    save_figure(figures.tracking(t, traces, TOL), out / figures.FILENAMES[1])
    settle = {"before": before["settle"], "after": best["settle"], "nsftsmc": nsftsmc["settle"]}
    save_figure(figures.settling(settle, args.heldout_t1, TOL), out / figures.FILENAMES[2])


def _print_summary(out: Path, state: dict, nsftsmc: dict) -> None:
    b, a, n = state["before"]["stats"], state["best"]["stats"], nsftsmc["stats"]
    it = state["best"]["iteration"]
    where = f"iteration {it}" if it is not None else "the --init gains (no iterate beat them)"
    print(f"best held-out cost {state['best']['cost']:.4g}: {where}")
    drop = 100 * (1 - a["mean_ise"] / b["mean_ise"])
    print(f"held-out mean ISE {b['mean_ise']:.4g} -> {a['mean_ise']:.4g} ({drop:.1f} % lower)")
    p95 = (b["settle_time_p95"], a["settle_time_p95"], n["settle_time_p95"])
    print(f"settling p95 {p95[0]:.3g} -> {p95[1]:.3g} s (NSFTSMC {p95[2]:.3g} s)")
    print(f"steady-state error {b['steady_state_error']:.3g} -> {a['steady_state_error']:.3g} rad")
    print(f"wrote {out}: gains.json, history.csv, report.json, {', '.join(figures.FILENAMES)}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting_errors(run, args)


if __name__ == "__main__":
    raise SystemExit(main())
