"""`python -m tuning.pareto`: the trade-off between the certified bound allowed and what tuning reaches.

For each bound B of --bounds this runs `python -m tuning.optimize_gains --max-t-max B --out WORK/B`
(with --tuner-args passed to every run), then collects the held-out mean ISE, p95 settling time and
steady-state error of each run's tuned gains, on the nominal plant and on the held-out plants, into
OUT/pareto.json and OUT/pareto.png.

A bound below the starting gains' own T_max needs a certified start: the run starts from
`certified_start(init, B)`, the starting gains with k2, k3, lambda2, lambda3, c3 and c4 multiplied by
the least common factor that brings T_max down to B (every rate mu1, mu2 of eq. 52 grows with each of
them, so T_max falls monotonically in the factor and bisection finds it).
"""

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

from matplotlib.figure import Figure

from sfftac_jax.bounds import DEFAULT_ZETA, t_max
from sfftac_jax.gains import SFFTACGains, gains_from_dict, gains_to_dict, load_gains
from sfftac_jax.io import prepare_out_dir, save_figure, write_json

SCALED_FOR_START = ("k2", "k3", "lambda2", "lambda3", "c3", "c4")


def certified_start(gains: SFFTACGains, bound: float, zeta: float = DEFAULT_ZETA) -> SFFTACGains:
    """`gains` if T_max <= bound, else those gains with SCALED_FOR_START times the least factor s >= 1
    (to 1e-9 relative) with T_max <= bound."""
    if t_max(gains, zeta) <= bound:
        return gains
    values = gains_to_dict(gains)

    def scaled(s):
        return gains_from_dict({**values, **{k: values[k] * s for k in SCALED_FOR_START}})

    lo, hi = 1.0, 2.0
    while t_max(scaled(hi), zeta) > bound:
        lo, hi = hi, 2 * hi
        if hi > 1e12:
            raise ValueError(f"no scaling of the gains brings T_max below {bound:g} s")
    while hi - lo > 1e-9 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if t_max(scaled(mid), zeta) > bound else (lo, mid)
    return scaled(hi)


def parse_bounds(text: str) -> list[float]:
    """'inf,60,17.57,10' -> [inf, 60.0, 17.57, 10.0]; each > 0."""
    out = []
    for part in text.split(","):
        try:
            b = float(part)
        except ValueError:
            raise ValueError(f"--bounds: {part!r} is not a number (or inf)") from None
        if not b > 0:
            raise ValueError(f"--bounds: each bound must be > 0 seconds, got {part}")
        out.append(b)
    return out


def _label(bound: float) -> str:
    return "inf" if math.isinf(bound) else f"{bound:g}"


def row(bound: float, report: dict, reference: dict) -> dict:
    """One line of the trade-off from a run's report.json; reference: the "before" part of a report
    whose start is --init itself (all runs share the held-out sets, so its numbers serve every row)."""
    after = report["after"]
    out = {"max_t_max": None if math.isinf(bound) else bound, "t_max": after["bounds"]["T_max"],
           "start_t_max": report["before"]["bounds"]["T_max"], "wall_s": report["wall_s"]}
    for name in report["heldout"]["sets"]:
        a, b = after[name], reference[name]
        out[name] = {"mean_ise": a["mean_ise"], "mean_ise_ratio_to_init": a["mean_ise"] / b["mean_ise"],
                     "settle_time_p95": a["settle_time_p95"], "steady_state_error": a["steady_state_error"],
                     "n_not_settled": a["n_not_settled"], "n": a["n"]}
    return out


def figure(rows: list[dict]) -> Figure:
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax_ise, ax_p95 = fig.subplots(1, 2)
    for name, marker in (("nominal", "o"), ("uncertain", "s")):
        pts = [(r["t_max"], r[name]) for r in rows if name in r]
        if not pts:
            continue
        t = [p[0] for p in pts]
        label = "nominal plant" if name == "nominal" else "held-out plants"
        ax_ise.plot(t, [p[1]["mean_ise_ratio_to_init"] for p in pts], marker, label=label)
        ax_p95.plot(t, [p[1]["settle_time_p95"] for p in pts], marker, label=label)
    for ax in (ax_ise, ax_p95):
        ax.set_xscale("log")
        ax.set_xlabel("certified T_max of the tuned gains (zeta = 0.5) [s]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    ax_ise.set_ylabel("held-out mean ISE / starting (paper) gains'")
    ax_p95.set_ylabel("held-out p95 settling time [s]")
    fig.suptitle("What the certificate costs: tuned gains under each bound on T_max")
    return fig


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tuning.pareto", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--bounds", default="inf,60,17.57,10", help="comma-separated T_max bounds [s] (default "
                   "inf,60,17.57,10)")
    p.add_argument("--work", required=True, metavar="DIR", help="the tuner runs go to DIR/<bound>")
    p.add_argument("--init", metavar="FILE.json", help="starting gains (default: the paper's)")
    p.add_argument("--tuner-args", default="", help="flags passed to every tuning.optimize_gains run")
    p.add_argument("--no-run", action="store_true", help="only collect DIR/<bound>/report.json of earlier runs")
    p.add_argument("--out", required=True, metavar="DIR", help="writes pareto.json and pareto.png there")
    args = p.parse_args(argv)
    try:
        bounds = parse_bounds(args.bounds)
        init = SFFTACGains() if args.init is None else load_gains(args.init)
        work, out = prepare_out_dir(args.work), prepare_out_dir(args.out)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    reports = {}
    for bound in bounds:
        run_dir = work / _label(bound)
        if not args.no_run:
            start = certified_start(init, bound)
            start_file = work / f"start_{_label(bound)}.json"
            write_json(start_file, gains_to_dict(start))
            cmd = [sys.executable, "-m", "tuning.optimize_gains", "--max-t-max", _label(bound), "--init",
                   str(start_file), "--out", str(run_dir), *args.tuner_args.split()]
            print(" ".join(cmd), flush=True)
            if subprocess.run(cmd).returncode != 0:
                print(f"error: the run for --max-t-max {_label(bound)} failed", file=sys.stderr)
                return 2
        try:
            reports[bound] = json.loads((Path(run_dir) / "report.json").read_text())
        except (OSError, ValueError) as e:
            print(f"error: cannot read {run_dir / 'report.json'}: {e}", file=sys.stderr)
            return 2
    unscaled = [r for r in reports.values() if r["before"]["gains"] == gains_to_dict(init)]
    if not unscaled:
        print("error: no run started from --init itself (every bound is below its T_max)", file=sys.stderr)
        return 2
    rows = [row(bound, report, unscaled[0]["before"]) for bound, report in reports.items()]
    write_json(out / "pareto.json", {"bounds": [None if math.isinf(b) else b for b in bounds], "runs": rows,
                                     "tuner_args": args.tuner_args})
    save_figure(figure(rows), out / "pareto.png")
    for r in rows:
        parts = [f"T_max bound {r['max_t_max'] or 'inf'}: tuned T_max {r['t_max']:.3g} s"]
        for name in ("nominal", "uncertain"):
            if name in r:
                x = r[name]
                parts.append(f"{name}: ISE x{x['mean_ise_ratio_to_init']:.3f}, p95 {x['settle_time_p95']:.3g} s, "
                             f"ss {x['steady_state_error']:.2g} rad, not settled {x['n_not_settled']}/{x['n']}")
        print("; ".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
