"""Adam against CMA-ES from their history.csv files: best held-out cost against rollouts used and wall time.

For the benchmark engineer, e.g.

    python -m tuning.optimize_gains --out runs/adam
    python -m tuning.optimize_gains --method cmaes --out runs/cmaes
    python -m tuning.compare --run adam=runs/adam --run cmaes=runs/cmaes --out runs/compare

or from Python: `compare_runs({"adam": "runs/adam", "cmaes": "runs/cmaes"})`. Both methods count a
rollout as one training solve of one state over --horizon (Adam's carries forward sensitivities,
so it costs more wall time than a CMA-ES one; the wall-time axis shows that). Held-out
evaluations are the same for both and are not counted as rollouts, but are in the wall time.
"""

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from sfftac_jax.io import prepare_out_dir, save_figure, write_json


def load_history(folder: str | Path) -> dict[str, np.ndarray]:
    """history.csv of a tuner run as float columns (empty fields -> NaN, in memory only)."""
    path = Path(folder) / "history.csv"
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise ValueError(f"cannot read {str(path)!r}: {e.strerror or e}") from None
    if not rows:
        raise ValueError(f"{str(path)!r} has no rows")
    return {k: np.array([float(r[k]) if r[k] != "" else math.nan for r in rows]) for k in rows[0]}


def held_out_curve(history: dict[str, np.ndarray]) -> dict[str, list[float]]:
    """The evaluated iterations: rollouts used, wall seconds and best held-out cost so far at each."""
    evaluated = np.isfinite(history["heldout_cost"])
    return {
        "iteration": history["iteration"][evaluated].astype(int).tolist(),
        "rollouts": history["rollouts"][evaluated].tolist(),
        "wall_s": history["wall_s"][evaluated].tolist(),
        "best_heldout_cost": history["best_heldout_cost"][evaluated].tolist(),
    }


def compare_runs(runs: dict[str, str | Path]) -> dict:
    """{label: held_out_curve + final numbers} for each run folder."""
    out = {}
    for label, folder in runs.items():
        curve = held_out_curve(load_history(folder))
        out[label] = {
            **curve,
            "final_best_heldout_cost": curve["best_heldout_cost"][-1],
            "total_rollouts": curve["rollouts"][-1],
            "total_wall_s": curve["wall_s"][-1],
        }
    return out


def comparison_figure(summary: dict) -> Figure:
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax_r, ax_w = fig.subplots(1, 2, sharey=True)
    for label, s in summary.items():
        ax_r.plot(s["rollouts"], s["best_heldout_cost"], "o-", ms=3, label=label)
        ax_w.plot(s["wall_s"], s["best_heldout_cost"], "o-", ms=3, label=label)
    ax_r.set_xlabel("training rollouts used")
    ax_w.set_xlabel("wall time [s]")
    ax_r.set_ylabel("best held-out cost so far")
    for ax in (ax_r, ax_w):
        ax.grid(alpha=0.3)
    ax_r.legend()
    return fig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tuning.compare", description=__doc__.splitlines()[0])
    p.add_argument("--run", action="append", required=True, metavar="LABEL=DIR", help="a tuner output folder")
    p.add_argument("--out", required=True, metavar="DIR", help="writes compare.json and compare.png there")
    args = p.parse_args(argv)
    try:
        runs = {}
        for item in args.run:
            label, sep, folder = item.partition("=")
            if not sep or not label or not folder:
                raise ValueError(f"--run {item!r}: expected LABEL=DIR")
            runs[label] = folder
        summary = compare_runs(runs)
        out = prepare_out_dir(args.out)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    write_json(out / "compare.json", summary)
    save_figure(comparison_figure(summary), out / "compare.png")
    for label, s in summary.items():
        print(f"{label}: best held-out cost {s['final_best_heldout_cost']:.4g} after {s['total_rollouts']:.0f} "
              f"rollouts, {s['total_wall_s']:.0f} s")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
