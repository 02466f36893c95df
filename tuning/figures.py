"""The tuner's three figures, as matplotlib Figures (no pyplot state; `sfftac_jax.io.save_figure` writes them).

tuning_cost.png      train and held-out cost against iteration, with the starting gains' held-out cost
tuning_tracking.png  err(t) = max_i |z1_i| for the paper's cases 1 and 2, before and after (and NSFTSMC)
tuning_settling.png  held-out settling times (0.01 rad) before and after (and NSFTSMC), as ECDFs
"""

import numpy as np
from matplotlib.figure import Figure

from sfftac_jax.montecarlo import percentile_inf

FILENAMES = ("tuning_cost.png", "tuning_tracking.png", "tuning_settling.png")

STYLES = {"before": ("C0", "-"), "after": ("C3", "-"), "nsftsmc": ("0.4", "--")}


def _finite_points(rows: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(iterations, values) of the rows where `key` holds a finite number."""
    pts = [(r["iteration"], r[key]) for r in rows if r[key] is not None and np.isfinite(r[key])]
    return np.array([p[0] for p in pts], float), np.array([p[1] for p in pts], float)


def cost_curves(history: list[dict], before_cost: float, horizon: float, heldout_t1: float) -> Figure:
    """history rows (see tuning.report.HISTORY_COLUMNS); before_cost: held-out cost of --init's gains."""
    fig = Figure(figsize=(7, 4), layout="constrained")
    ax = fig.add_subplot()
    it, c = _finite_points(history, "train_cost")
    ax.plot(it, c, color="C0", lw=1, label=f"train batch ({horizon:g} s)")
    it, c = _finite_points(history, "heldout_cost")
    ax.plot(it, c, "o-", color="C3", ms=4, label=f"held-out (ACCURATE, {heldout_t1:g} s)")
    if np.isfinite(before_cost):
        ax.axhline(before_cost, color="0.4", ls="--", lw=1, label="held-out, starting gains as given")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost (mean ISE + w_time ITAE + w_band band)")
    ax.set_title("Gain tuning: cost")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def tracking(t: np.ndarray, traces: dict[str, dict[int, np.ndarray]], tol: float) -> Figure:
    """traces: {"before" | "after" | "nsftsmc": {case: err (N,)}} on the grid t (N,)."""
    cases = sorted(next(iter(traces.values())))
    fig = Figure(figsize=(10, 4), layout="constrained")
    axes = fig.subplots(1, len(cases), sharey=True)
    for ax, case in zip(np.atleast_1d(axes), cases, strict=True):
        for name, by_case in traces.items():
            color, ls = STYLES[name]
            ax.semilogy(t, np.maximum(by_case[case], 1e-12), color=color, ls=ls, lw=1, label=name)
        ax.axhline(tol, color="k", lw=0.6, ls=":", label=f"{tol:g} rad")
        ax.set_title(f"paper case {case}")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3, which="both")
    np.atleast_1d(axes)[0].set_ylabel("err(t) = max_i |z1_i|  [rad]")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    return fig


def settling(panels: dict[str, dict[str, np.ndarray]], t1: float, tol: float) -> Figure:
    """ECDFs of settling times, one panel per held-out set ("nominal", "uncertain"), each
    {"before" | "after" | "nsftsmc": settle times}; never-settled states (inf) stay below 1 at the right edge."""
    titles = {"nominal": "Held-out states, nominal plant", "uncertain": "Held-out states, held-out plants"}
    fig = Figure(figsize=(7 * len(panels), 4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels), sharey=True))
    for ax, (panel, settle) in zip(axes, panels.items(), strict=True):
        for name, s in settle.items():
            s = np.sort(np.asarray(s, np.float64))
            color, ls = STYLES[name]
            frac = np.arange(1, s.size + 1) / s.size
            finite = np.isfinite(s)
            p95 = percentile_inf(s, 95.0)
            label = f"{name} (p95 {p95:.2f} s)" if np.isfinite(p95) else f"{name} (p95 never)"
            last = frac[finite][-1] if finite.any() else 0.0
            x, y = np.r_[0.0, s[finite], t1], np.r_[0.0, frac[finite], last]
            ax.step(x, y, where="post", color=color, ls=ls, label=label)
        ax.axhline(0.95, color="k", lw=0.6, ls=":")
        ax.set_xlim(0, t1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(f"settling time at {tol:g} rad [s]")
        ax.set_title(titles.get(panel, panel))
        ax.legend(fontsize=8, loc="lower right")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("fraction of held-out states settled")
    return fig
