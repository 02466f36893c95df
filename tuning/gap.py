"""The optimality gap on the held-out sets: each controller's ISE over the least ISE any torque reaches.

ISE* of a held-out (state, plant) row comes from a bound.npz of `python -m sfftac_jax bound`
(docs/bound.md): an open-loop optimum with the plant and the disturbance known in advance, so no
causal controller reaches it and ISE / ISE* >= 1 says how much headroom is left. The bound is
expensive (seconds per state), so the tuner does not compute it: it reads bound files and uses the
one whose states and plants are exactly those of a held-out set and whose settings are those of the
held-out rollouts: the horizon t1, the torque limit u_max, and a disturbance that stands for the full
one they face (full, or slow, which moves ISE* by < 1e-4, docs/bound.md). A file that holds the
rows but differs in a setting, or does not record it, is not used, and the tuner says why
(`settings_mismatch`): an ISE* of another horizon would give a meaningless ratio. The committed files
cover the default held-out sets (64 states, seed 1000; nominal plant, and held-out plants of seed 2000;
t1 = 10 s, u_max = 30 N m, disturbance slow):

    python -m sfftac_jax bound --n 64 --seed 1000 --out DIR
    python -m sfftac_jax bound --n 64 --seed 1000 --plant-spread 0.2 --payload 0:0.5 --plant-seed 2000 \
        --no-jit --out DIR
"""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from sfftac_jax.io import load_npz
from sfftac_jax.montecarlo import initial_error_norm
from sfftac_jax.optimal_control import DISTURBANCES
from sfftac_jax.plant import paper_true_arm
from sfftac_jax.reference import PaperReference
from sfftac_jax.uncertainty import PLANT_FIELDS

HERE = Path(__file__).parent
DEFAULT_BOUND_FILES = (HERE / "heldout_bound_nominal.npz", HERE / "heldout_bound_uncertain.npz")
"""The bounds of the default held-out sets (the commands above), shipped with the package."""

FIGURE = "tuning_gap.png"

SETTINGS = ("t1", "u_max", "disturbance")
"""The settings of `bound` that change ISE*, recorded in bound.npz (t1 also as the grid t's end)."""

SHIPPED_FIELDS = ("x0", "ise_star", "converged", "intervals", "sfftac_ise", "nsftsmc_ise", *SETTINGS)
"""The fields of a bound.npz kept in the shipped files, with every plant_<field>."""

ROLLOUT_DISTURBANCES = ("full", "slow")
"""The bound disturbances that stand for the full one of the held-out rollouts (slow: ISE* within 1e-4)."""


def load_bound(path: str | Path) -> dict:
    """x0 (N, 4), ise_star (N,), converged (N,), plant_<field> (N,) and those of SETTINGS it records
    (t1 and u_max floats, disturbance a str) of a bound.npz, and its path; a file written without plant
    fields is on the paper's true plant. ValueError (one line) if it is not a bound file of the two-link arm."""
    name = f"--bound: {str(path)!r}"
    data = load_npz(path, "--bound:")  # a regular file, every member's header checked (sfftac_jax.io)
    missing = {"x0", "ise_star", "converged"} - set(data)
    if missing:
        raise ValueError(f"{name} has no {', '.join(sorted(missing))}: not a bound.npz")
    x0 = data["x0"]
    if x0.ndim != 2 or x0.shape[1] != 4 or x0.dtype.kind not in "iuf":
        raise ValueError(f"{name}: x0 is a {x0.dtype} array of shape {x0.shape}, not (N, 4) states of the two-link arm")
    n = len(x0)
    for f in PLANT_FIELDS:
        data.setdefault(f"plant_{f}", np.full(n, float(getattr(paper_true_arm(), f))))
    for key in ("ise_star", "converged", *(f"plant_{f}" for f in PLANT_FIELDS)):
        if data[key].shape != (n,) or data[key].dtype.kind not in "biuf":
            raise ValueError(f"{name}: {key} is a {data[key].dtype} array of shape {data[key].shape}, not ({n},)")
    ise_star = np.asarray(data["ise_star"], np.float64)
    bad = np.flatnonzero(~(ise_star >= 0) & ~np.isnan(ise_star))  # NaN: a state the optimiser did not converge on
    if bad.size or np.isinf(ise_star).any():
        first = bad[0] if bad.size else int(np.flatnonzero(np.isinf(ise_star))[0])
        raise ValueError(f"{name}: ise_star must be a least ISE, finite and >= 0 (or NaN where not converged); "
                         f"row {first} is {ise_star[first]:g}")
    out = {**data, "path": str(path)}
    if "t1" not in data and "t" in data and data["t"].ndim == 1 and data["t"].size:
        out["t1"] = data["t"][-1]  # bound files written before t1 was recorded have the grid
    for key in ("t1", "u_max"):
        if key in out:
            v = np.asarray(out[key])
            if v.shape != () or v.dtype.kind not in "iuf" or not float(v) > 0:
                raise ValueError(f"{name}: {key} is not one positive number")
            out[key] = float(v)
    if "disturbance" in out:
        v = np.asarray(out["disturbance"])
        if v.shape != () or v.dtype.kind != "U" or str(v) not in DISTURBANCES:
            raise ValueError(f"{name}: disturbance is not one of {', '.join(DISTURBANCES)}")
        out["disturbance"] = str(v)
    return out


def settings_mismatch(bound: dict, t1: float, u_max: float) -> str | None:
    """Why the bound's ISE* is not the least ISE of the held-out rollouts (horizon t1, torque limit
    u_max on each joint, full disturbance), or None if its settings are theirs."""
    missing = [k for k in SETTINGS if k not in bound]
    if missing:
        return f"{bound['path']} records no {', '.join(missing)} (written by an older `bound`; run it again)"
    if abs(bound["t1"] - t1) > 1e-9 * max(1.0, t1):
        return f"{bound['path']} is over t1 = {bound['t1']:g} s, the held-out rollouts over {t1:g} s"
    if abs(bound["u_max"] - u_max) > 1e-12 * u_max:
        return f"{bound['path']} has u_max = {bound['u_max']:g} N m, the held-out rollouts {u_max:g} N m"
    if bound["disturbance"] not in ROLLOUT_DISTURBANCES:
        return f"{bound['path']} has disturbance {bound['disturbance']!r}, the held-out rollouts the full one"
    return None


MATCH_RTOL = 1e-12
"""Relative tolerance (and absolute, for values near 0) within which a held-out row is the bound's row. The
rows are drawn from seeds: another jaxlib or CPU may round the draw's last bits differently, which must not
silently drop a shipped bound. Moving a state or plant by 1e-12 moves its ISE* far less than the NLP's own
tolerance does."""


def matching_rows(bound: dict, x0s: np.ndarray, plants) -> np.ndarray | None:
    """Index into the bound's rows of each (x0, plant) row (the first within MATCH_RTOL in every entry), or None
    unless every row is there."""
    def table(x0, field):
        columns = [np.asarray(field(f), float).reshape(len(x0), -1) for f in PLANT_FIELDS]
        return np.column_stack([np.asarray(x0, float), *columns])

    keys = table(bound["x0"], lambda f: bound[f"plant_{f}"])
    rows = table(x0s, lambda f: getattr(plants, f))
    if keys.shape[1] != rows.shape[1]:
        return None
    close = np.all(np.abs(rows[:, None, :] - keys[None, :, :]) <= MATCH_RTOL * (1.0 + np.abs(keys[None, :, :])),
                   axis=-1)
    if not np.all(np.any(close, axis=1)):
        return None
    return np.argmax(close, axis=1)


def optimality_gap(x0s: np.ndarray, ise: dict[str, np.ndarray], bound: dict, idx: np.ndarray) -> dict:
    """ISE / ISE* per row for each controller in `ise` ({name: (N,)}), their means over the rows whose
    bound converged, and the rows themselves (x0, ||z1(0)||, ISE*, each ISE and ratio)."""
    ise_star = np.where(bound["converged"][idx], bound["ise_star"][idx], np.nan)
    ok = np.isfinite(ise_star)
    norm = initial_error_norm(x0s, np.asarray(PaperReference()(0.0)[0]))
    ratios = {name: np.asarray(v, float) / ise_star for name, v in ise.items()}
    return {
        "n": int(len(x0s)),
        "n_bound_converged": int(ok.sum()),
        "mean_ise_star": float(np.mean(ise_star[ok])) if ok.any() else None,
        "mean_ratio": {name: float(np.mean(r[ok])) if ok.any() else None for name, r in ratios.items()},
        "ratio_of_means": {name: float(np.mean(np.asarray(ise[name])[ok]) / np.mean(ise_star[ok])) if ok.any()
                           else None for name in ise},
        "min_ratio": {name: float(np.min(r[ok])) if ok.any() else None for name, r in ratios.items()},
        "rows": [
            {"x0": x0s[i].tolist(), "z1_0_norm": float(norm[i]), "ise_star": float(ise_star[i]),
             **{f"{name}_ise": float(ise[name][i]) for name in ise},
             **{f"{name}_ratio": float(ratios[name][i]) for name in ise}}
            for i in range(len(x0s))
        ],
    }


def figure(gaps: dict[str, dict]) -> Figure:
    """ISE / ISE* against ||z1(0)||, one panel per held-out set, one colour per controller."""
    titles = {"nominal": "nominal plant", "uncertain": "held-out plants"}
    styles = {"before": ("C0", "o"), "after": ("C3", "s"), "nsftsmc": ("0.4", "^")}
    labels = {"before": "paper gains", "after": "tuned", "nsftsmc": "NSFTSMC"}
    fig = Figure(figsize=(6 * len(gaps), 4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(gaps), sharey=True))
    for ax, (name, g) in zip(axes, gaps.items(), strict=True):
        norm = np.array([r["z1_0_norm"] for r in g["rows"]])
        for ctrl, (color, marker) in styles.items():
            ratio = np.array([r[f"{ctrl}_ratio"] for r in g["rows"]])
            ax.scatter(norm, ratio, s=12, color=color, marker=marker,
                       label=f"{labels[ctrl]} (mean {g['mean_ratio'][ctrl]:.3f})")
        ax.axhline(1.0, color="k", lw=0.8, ls="--", label="ISE* (open-loop optimum)")
        ax.set_xlabel("||z1(0)|| [rad]")
        ax.set_title(f"Optimality gap, held-out states, {titles.get(name, name)}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("ISE / ISE*")
    return fig


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys

    from sfftac_jax.io import write_npz

    p = argparse.ArgumentParser(prog="python -m tuning.gap",
                                description="Copy a bound.npz keeping only the fields the optimality gap reads.")
    p.add_argument("bound", metavar="BOUND.npz")
    p.add_argument("out", metavar="OUT.npz")
    args = p.parse_args(argv)
    try:
        data = load_bound(args.bound)
        write_npz(args.out, **{k: v for k, v in data.items() if k in SHIPPED_FIELDS or k.startswith("plant_")})
        missing = [k for k in SETTINGS if k not in data]
        if missing:
            print(f"note: {args.bound} records no {', '.join(missing)}: the tuner will not use it", file=sys.stderr)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
