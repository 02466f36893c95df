"""Held-out cost against rollouts used and against wall time: the gradient tuner (adam) against CMA-ES
and plain random search.

    python -m benchmarks.tuner --work DIR [--methods adam,cmaes,random] [--tuner-args "--iters 50 --batch 16"]
                               [--adam-args "..."] [--cmaes-args "..."] [--random-args "..."] [--no-run]
                               [--out FILE.json]

For each method this runs `python -m tuning.optimize_gains --method METHOD --out DIR/METHOD` with the
given flags (unless --no-run, which only reads what an earlier run left in DIR/METHOD), then reads
DIR/METHOD/history.csv (columns: iteration, train cost, held-out cost, gradient norm, wall seconds,
rollouts used; matched by name) and writes the two curves, a table, and DIR/tuner.png (held-out cost
against rollouts and against wall time).
"""

import argparse
import csv
import math
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sfftac_jax.io import OutputError, prepare_out_dir, save_figure

from .common import RESULTS_DIR, check_out, save, script, script_parser, table

METHODS = ("adam", "cmaes", "random")
COLUMNS = {
    "iteration": ("iteration", "iter", "step"),
    "train": ("train",),
    "best_held_out": ("best",),
    "held_out": ("held", "val", "test"),
    "wall_s": ("wall", "time", "seconds"),
    "rollouts": ("rollout",),
}
"""history.csv column -> name fragments it may be spelled with (the first header containing one wins, among
the headers not taken by an earlier key). train and best_held_out are optional."""
OPTIONAL = ("train", "best_held_out")


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("tuner", __doc__)
    # A str, not a Path: Path('') is the current folder, and an empty --work must be refused, not used.
    p.add_argument("--work", required=True, metavar="DIR", help="folder of the tuner runs (DIR/METHOD)")
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of adam,cmaes,random")
    p.add_argument("--tuner-args", default="", help="flags passed to every tuning.optimize_gains run")
    p.add_argument("--adam-args", default="", help="extra flags for the adam run")
    p.add_argument("--cmaes-args", default="", help="extra flags for the cmaes run")
    p.add_argument("--random-args", default="", help="extra flags for the random-search run")
    p.add_argument("--no-run", action="store_true", help="only read DIR/METHOD/history.csv of earlier runs")
    p.add_argument("--out", type=Path, default=RESULTS_DIR / "tuner.json", metavar="FILE.json",
                   help="where the raw numbers go (default benchmarks/results/tuner.json)")
    return p


def _float(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def read_history(path: Path) -> dict[str, np.ndarray]:
    """history.csv -> {iteration, train, held_out, wall_s, rollouts}: float arrays (NaN where a cell is empty)."""
    if not path.is_file():
        raise OutputError(f"{str(path)!r} does not exist: run the tuner first (or drop --no-run)")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        headers = reader.fieldnames or []
        rows = list(reader)
    found = {}
    for key, fragments in COLUMNS.items():
        free = [h for h in headers if h not in found.values()]
        match = next((h for h in free if any(frag in h.lower() for frag in fragments)), None)
        if match is None and key not in OPTIONAL:
            raise OutputError(f"{str(path)!r}: no column for {key} among {headers}")
        found[key] = match
    return {key: np.array([_float(r[h]) if h else math.nan for r in rows]) for key, h in found.items()}


def curve_summary(method: str, h: dict[str, np.ndarray]) -> dict:
    """Best held-out cost so far (the tuner's own column if it writes one, which counts the starting gains;
    else the running minimum of the held-out cost), against rollouts and wall time, at the evaluated iterations."""
    evaluated = np.isfinite(h["held_out"])
    best = np.fmin.accumulate(np.where(evaluated, h["held_out"], np.inf))
    if np.isfinite(h["best_held_out"]).any():
        best = np.where(np.isfinite(h["best_held_out"]), h["best_held_out"], best)
    last = len(h["iteration"]) - 1
    return {
        "method": method,
        "iterations": int(np.nanmax(h["iteration"])) if len(h["iteration"]) else 0,
        "rollouts": float(h["rollouts"][last]) if last >= 0 else None,
        "wall_s": float(h["wall_s"][last]) if last >= 0 else None,
        "first_held_out": float(h["held_out"][evaluated][0]) if evaluated.any() else None,
        "best_held_out": float(best[last]) if evaluated.any() else None,
        "curve": {
            "rollouts": h["rollouts"][evaluated], "wall_s": h["wall_s"][evaluated],
            "held_out": h["held_out"][evaluated], "best_held_out": best[evaluated],
        },
    }


def rollouts_to_reach(summary: dict, target: float) -> float | None:
    """Rollouts after which the best held-out cost is <= target (None if never)."""
    c = summary["curve"]
    hit = np.nonzero(np.asarray(c["best_held_out"]) <= target)[0]
    return float(c["rollouts"][hit[0]]) if hit.size else None


def plot(summaries: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for s in summaries:
        c = s["curve"]
        axes[0].plot(c["rollouts"], c["best_held_out"], marker=".", label=s["method"])
        axes[1].plot(c["wall_s"], c["best_held_out"], marker=".", label=s["method"])
    for ax, xlabel in zip(axes, ("rollouts used", "wall time [s]"), strict=True):
        ax.set_xlabel(xlabel)
        ax.set_ylabel("best held-out cost so far")
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.suptitle("tuning.optimize_gains: gradient (adam) against CMA-ES and random search")
    save_figure(fig, path)


@script
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or any(m not in METHODS for m in methods):
        parser.error(f"--methods: choose from {','.join(METHODS)}")
    work = prepare_out_dir(args.work)
    check_out(args.out)  # a shared folder, as benchmarks/results

    runs = {}
    for method in methods:
        run_dir = work / method
        # The committed comparison (results/tuner*.json) is of the continuous loop, the tuner's default when it ran.
        cmd = [sys.executable, "-m", "tuning.optimize_gains", "--method", method, "--out", str(run_dir),
               "--rate", "continuous", *shlex.split(args.tuner_args), *shlex.split(getattr(args, f"{method}_args"))]
        runs[method] = {"command": shlex.join(cmd)}
        if args.no_run:
            continue
        print(f"running {shlex.join(cmd)}", flush=True)
        start = time.perf_counter()
        rc = subprocess.call(cmd)
        runs[method].update(returncode=rc, wall_s=time.perf_counter() - start)
        if rc != 0:
            print(f"error: the {method} run exited with code {rc}", file=sys.stderr)
            return 2

    summaries = [curve_summary(m, read_history(work / m / "history.csv")) for m in methods]
    if len(summaries) >= 2 and all(s["best_held_out"] is not None for s in summaries):
        target = max(s["best_held_out"] for s in summaries)  # the worst method's best: all reach it
        for s in summaries:
            s["rollouts_to_reach_common_best"] = rollouts_to_reach(s, target)
        print(f"common target (the worst method's best held-out cost): {target:.6g}")
    print(table(summaries, [("method", "method", ""), ("iterations", "iters", "d"), ("rollouts", "rollouts", ".0f"),
                            ("wall_s", "wall s", ".1f"), ("first_held_out", "held-out first", ".5g"),
                            ("best_held_out", "held-out best", ".5g"),
                            ("rollouts_to_reach_common_best", "rollouts to common best", ".0f")]))
    plot(summaries, work / "tuner.png")
    save(args.out, "tuner", {"work": str(work), "methods": methods, "runs": runs}, summaries)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
