"""`python -m tuning.fair_table --out DIR`: every registered controller tuned the same way, on the same held-out data.

Runs `python -m tuning.optimize_gains --controller NAME` for each controller (default: every registered one)
with one budget and one set of seeds (the tuner's defaults unless given: the same training batches, plants
and sensor noise, the same held-out states, plants and noise), each into DIR/NAME/, and tabulates from their
reports, for each controller at its defaults and tuned, on every held-out condition:

    continuous loop      nominal plant, held-out plants              (report "before" / "after")
    1 kHz, noise 1e-3 rad / 0.1 rad/s, and 500 Hz, noise 1e-4 / 1e-2 (report "deployment"), both plant sets

mean ISE, settling time p50 / p95 / worst (never settled = inf), states not settled, steady-state error,
peak |u|, torque variation per second (digital loop), the certified T_max where the controller has a
certificate, and the tuning wall time. Writes DIR/fair_table.json, fair_table.csv, fair_table.md (the tables
of docs/fair_table.md) and fair_table.png. `--reuse` keeps a controller's finished run (its report.json
written with the same options) instead of tuning it again, and continues one that has a checkpoint of the
same training options (`--resume`): an interrupted run, or one finished with other reporting options (say
`--no-deployment`, whose deployment check then runs on the tuned gains without tuning again).
"""

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from sfftac_jax.cli import controller_list
from sfftac_jax.controllers import controller_names, get_controller
from sfftac_jax.io import output_set, prepare_out_dir, save_figure, write_json, write_text
from sfftac_jax.parameters import read_json
from sfftac_jax.plots import controller_color

from . import checkpoint, deployment

CONDITIONS = {
    "continuous, nominal plant": ("report", "nominal"),
    "continuous, held-out plants": ("report", "uncertain"),
    "1 kHz + noise 1e-3, nominal plant": ("1khz_noise_1e-3", "nominal"),
    "1 kHz + noise 1e-3, held-out plants": ("1khz_noise_1e-3", "uncertain"),
    "500 Hz + noise 1e-4, nominal plant": ("500hz_noise_1e-4", "nominal"),
    "500 Hz + noise 1e-4, held-out plants": ("500hz_noise_1e-4", "uncertain"),
}
"""The table's conditions: (where in a tuner's report, which held-out set)."""

COLUMNS = ("controller", "gains", "condition", "mean_ise", "settle_time_p50", "settle_time_p95", "settle_time_max",
           "n_not_settled", "n", "steady_state_error", "peak_abs_u", "torque_variation_mean", "t_max",
           "tuning_wall_s")
"""fair_table.csv / the rows of fair_table.json: gains 'defaults' or 'tuned'; settling times [s] (inf: some state
never settled); steady_state_error [rad]; peak_abs_u the largest over joints [N m]; torque_variation_mean
[N m / s], digital conditions only; t_max the certified T_max(zeta = 0.5) [s] (empty without a certificate);
tuning_wall_s the tuner's wall time for that controller (tuned rows)."""

PASSED = ("--iters", "--batch", "--horizon", "--seed", "--robot", "--rate", "--noise-q", "--noise-qd",
          "--heldout", "--heldout-t1", "--eval-every", "--method", "--adversary")
"""Tuner options this command passes on, the same to every controller."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tuning.fair_table", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, metavar="DIR", help="writes DIR/NAME/ per controller and the tables")
    p.add_argument("--controllers", type=controller_list, default=None, metavar="NAME[,NAME...]",
                   help=f"controllers to tune (default: every registered one: {', '.join(controller_names())})")
    p.add_argument("--reuse", action="store_true",
                   help="keep a controller's finished run in DIR/NAME; continue one with a checkpoint of the same "
                        "training options (interrupted, or finished with other reporting options)")
    g = p.add_argument_group("the budget and seeds, the same for every controller (default: the tuner's)")
    for flag in PASSED:
        g.add_argument(flag, metavar="VALUE", help=f"passed to python -m tuning.optimize_gains {flag}")
    g.add_argument("--no-deployment", action="store_true",
                   help="passed to python -m tuning.optimize_gains: no deployment check (the digital conditions "
                        "then come from the held-out sets of the training loop, where it is one of them)")
    return p


def tuner_argv(args: argparse.Namespace, name: str) -> list[str]:
    """The tuner's options for `name`, without --out (the run's folder is DIR/NAME)."""
    argv = ["--controller", name]
    for flag in PASSED:
        value = getattr(args, flag.lstrip("-").replace("-", "_"))
        if value is not None:
            argv += [flag, value]
    if args.no_deployment:
        argv.append("--no-deployment")
    return argv


class TunerFailed(RuntimeError):
    """The tuner of one controller exited with an error; it has said why, in its own line."""


def tune(args: argparse.Namespace, name: str, out: Path) -> float:
    """Tune `name` into `out` (or keep a finished run there with --reuse); the tuner's wall time [s]."""
    from . import optimize_gains

    report = out / "report.json"
    argv = tuner_argv(args, name)
    if args.reuse and report.is_file() and (out / "fair_table_argv.json").is_file():
        if read_json(out / "fair_table_argv.json", "run record") == argv:
            return float(read_json(report, "report")["wall_s"])
    resume = args.reuse and (out / checkpoint.FILENAME).is_file()
    start = time.perf_counter()
    # A checkpoint of other options: the tuner continues it (it refuses one whose training options differ),
    # so a finished run's final evaluation and checks run again under the new reporting options.
    rc = optimize_gains.main([*argv, "--resume" if resume else "--out", str(out)])
    if rc != 0:
        raise TunerFailed(rc)
    write_json(out / "fair_table_argv.json", argv)
    # A continued run's wall time is the tuner's own record, summed over its sessions.
    return float(read_json(report, "report")["wall_s"]) if resume else time.perf_counter() - start


def rows_of(name: str, report: dict, wall: float) -> list[dict]:
    """The table's rows of one controller's tuner report."""
    cls = get_controller(name)
    rows = []
    for which, label in (("before", "defaults"), ("after", "tuned")):
        t_max = report[which].get("bounds", {}).get("T_max") if cls.certified else None
        for condition, (where, set_name) in CONDITIONS.items():
            if where == "report":
                s = report[which].get(set_name)
            else:
                s = (report.get("deployment") or {}).get(which, {}).get(where, {}).get(set_name)
                if s is None and report.get("config", {}).get("digital") == deployment.CONDITIONS[where].describe():
                    # The training loop is this condition: its held-out sets are the same rows and noise.
                    s = report[which].get(f"digital_{set_name}")
            if s is None:
                continue
            rows.append({
                "controller": name, "gains": label, "condition": condition,
                "mean_ise": s["mean_ise"], "settle_time_p50": _inf(s["settle_time_p50"]),
                "settle_time_p95": _inf(s["settle_time_p95"]), "settle_time_max": _inf(s["settle_time_max"]),
                "n_not_settled": s["n_not_settled"], "n": s["n"], "steady_state_error": s["steady_state_error"],
                "peak_abs_u": float(np.max(s["peak_abs_u"])), "torque_variation_mean": s.get("torque_variation_mean"),
                "t_max": t_max, "tuning_wall_s": wall if label == "tuned" else None,
            })
    return rows


def _inf(x):
    return math.inf if x is None else float(x)


def _cell(key: str, v) -> str:
    if v is None:
        return ""
    if key in ("n_not_settled", "n"):
        return str(int(v))
    if isinstance(v, float) and math.isinf(v):
        return "never"
    if key.startswith("settle") or key in ("t_max", "tuning_wall_s"):
        return f"{v:.2f}" if key != "tuning_wall_s" else f"{v:.0f}"
    return f"{v:.3g}"


def table_csv(rows: list[dict]) -> str:
    lines = [",".join(COLUMNS)]
    for r in rows:
        lines.append(",".join("" if r[c] is None else str(r[c]) for c in COLUMNS))
    return "\n".join(lines) + "\n"


def table_markdown(rows: list[dict]) -> str:
    """One Markdown table per condition, controllers in registry order, defaults then tuned."""
    out = []
    head = ("controller", "gains", "mean ISE", "settle p50 [s]", "p95 [s]", "worst [s]", "not settled",
            "SSE [rad]", "peak abs u [N m]", "TV [N m/s]", "T_max [s]", "tuning [s]")
    keys = ("mean_ise", "settle_time_p50", "settle_time_p95", "settle_time_max", "n_not_settled",
            "steady_state_error", "peak_abs_u", "torque_variation_mean", "t_max", "tuning_wall_s")
    for condition in CONDITIONS:
        these = [r for r in rows if r["condition"] == condition]
        if not these:
            continue
        out += [f"**{condition}** ({these[0]['n']} held-out states)", "", "| " + " | ".join(head) + " |",
                "|" + "---|" * len(head)]
        for r in these:
            label = get_controller(r["controller"]).label
            cells = [label, r["gains"]] + [_cell(k, r[k]) for k in keys]
            cells[6] = f"{cells[6]} / {r['n']}"
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def figure(rows: list[dict]) -> Figure:
    """Mean ISE and settling p95, defaults against tuned, per controller and condition."""
    names = list(dict.fromkeys(r["controller"] for r in rows))
    conditions = [c for c in CONDITIONS if any(r["condition"] == c for r in rows)]
    fig = Figure(figsize=(12, 7), layout="constrained")
    axes = fig.subplots(2, 1, sharex=True)
    width = 0.8 / (2 * len(names))
    x = np.arange(len(conditions))
    for j, name in enumerate(names):
        for k, gains in enumerate(("defaults", "tuned")):
            pick = {r["condition"]: r for r in rows if r["controller"] == name and r["gains"] == gains}
            offset = (2 * j + k - len(names) + 0.5) * width
            style = dict(color=controller_color(name), alpha=0.45 if gains == "defaults" else 1.0,
                         label=f"{get_controller(name).label}, {gains}")
            ise = [pick[c]["mean_ise"] if c in pick else np.nan for c in conditions]
            p95 = [pick[c]["settle_time_p95"] if c in pick else np.nan for c in conditions]
            axes[0].bar(x + offset, ise, width, **style)
            axes[1].bar(x + offset, np.minimum(p95, 10.0), width, **style)
    axes[0].set_ylabel("mean ISE [rad^2 s]")
    axes[1].set_ylabel("settling p95 [s] (10: never)")
    axes[1].set_xticks(x, [c.replace(", ", "\n") for c in conditions], fontsize=8)
    # Above the bars: inside the axes it covers a condition's group.
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncol=len(names), fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3, axis="y")
    return fig


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    names = controller_names() if args.controllers is None else args.controllers
    try:
        out = prepare_out_dir(args.out)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows, runs = [], {}
    for name in names:
        print(f"== tuning {get_controller(name).label} ({name}) ==", flush=True)
        try:
            wall = tune(args, name, out / name)
        except TunerFailed:
            return 2  # the tuner's own line says why: a second one would repeat it
        report = read_json(out / name / "report.json", "report")
        runs[name] = {"folder": name, "tuning_wall_s": wall, "argv": tuner_argv(args, name),
                      "certified": get_controller(name).certified,
                      "defaults": report["before"]["gains"], "tuned": report["after"]["gains"]}
        rows += rows_of(name, report, wall)
    with output_set(out) as stage:  # the four files appear together or not at all
        write_json(stage / "fair_table.json", {"controllers": runs, "conditions": list(CONDITIONS), "rows": rows})
        write_text(stage / "fair_table.csv", table_csv(rows))
        write_text(stage / "fair_table.md", table_markdown(rows))
        save_figure(figure(rows), stage / "fair_table.png")
    print(f"wrote {out}: fair_table.json, fair_table.csv, fair_table.md, fair_table.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
