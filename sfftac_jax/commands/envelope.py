"""`envelope`: the deployment envelope of a set of gains: sample rates by sensor-noise levels (docs/digital.md).

Every cell is a Monte-Carlo over the same held-out states (by default the tuner's: seed 1000, plants of seed
2000 with spread 0.2 and payload 0 to 0.5 kg, sensor noise of seed 3000, so a cell reproduces the tuner's
deployment check), on the nominal plant and on uncertain plants, for the given gains, the paper's gains and
NSFTSMC. The continuous loop has exact measurements, so it appears in the noise-free column only.
"""

import argparse
import math

import jax
import numpy as np
from tqdm import tqdm

from ..cli import (
    UsageError,
    add_plant_engine_arguments,
    add_robot_argument,
    payload_range,
    plant_spread,
    plant_summary,
    positive_float,
    positive_int,
    resolve_robot,
    seed_int,
    true_plant,
)
from ..controllers import get_controller, load_params
from ..digital import MAX_RATE, DigitalLoop
from ..gains import SFFTACGains
from ..io import output_set, prepare_out_dir, save_figure, write_json, write_text
from ..metrics import TOL
from ..montecarlo import percentile_inf, run_rollouts
from ..parameters import to_dict
from ..uncertainty import PlantSpread, batch_of, sample_plants
from .simulate import check_horizon

RATES = (None, 2000, 1000, 500, 200, 100)
"""Sample rates of the grid [Hz]; None is the continuous loop."""
NOISE_LEVELS = {"none": (0.0, 0.0), "1e-4/1e-2": (1e-4, 1e-2), "1e-3/1e-1": (1e-3, 0.1)}
"""Std of the Gaussian noise on each measured q_i [rad] and qd_i [rad/s], by the label 'q/qd' of the outputs."""
CSV_COLUMNS = ("controller", "rate_hz", "noise", "plants", "n", "fraction_settled", "n_not_settled", "n_failed",
               "mean_ise", "settle_time_p95", "settle_time_worst", "steady_state_error", "torque_variation_mean")


def add_parser(sub) -> None:
    p = sub.add_parser(
        "envelope",
        help="deployment envelope: settled fraction, ISE, worst settling time and torque variation by rate and noise",
        description=(
            "Run a grid of sample rates (continuous, 2000, 1000, 500, 200, 100 Hz) by sensor-noise levels (none, "
            "1e-4 rad / 1e-2 rad/s, 1e-3 rad / 0.1 rad/s) on held-out states, on the nominal plant and on uncertain "
            "plants, for the given SFFTAC gains, the paper's gains and NSFTSMC. Writes DIR/envelope.json, "
            "DIR/envelope.csv and DIR/envelope.png (docs/digital.md)."
        ),
    )
    p.add_argument("--gains", metavar="FILE.json", help="SFFTAC gains JSON (docs/metrics.md); default: the paper's")
    add_robot_argument(p)
    p.add_argument("--n", type=positive_int, default=64, help="held-out initial states (default 64)")
    p.add_argument("--seed", type=seed_int, default=1000, help="their seed (default 1000, the tuner's held-out)")
    p.add_argument("--plant-seed", type=seed_int, default=2000, help="seed of the uncertain plants (default 2000)")
    p.add_argument("--plant-spread", type=plant_spread, default=0.2, metavar="S", help="their spread (default 0.2)")
    p.add_argument("--payload", type=payload_range, default=(0.0, 0.5), metavar="LO:HI",
                   help="their payload range [kg] (default 0:0.5)")
    p.add_argument("--noise-seed", type=seed_int, default=3000, help="seed of the sensor noise (default 3000)")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s], a multiple of 0.01 (default 10)")
    p.add_argument("--rates", default=DEFAULT_RATES,
                   help="comma-separated rates in Hz or 'continuous' (default: the whole grid; with --plant mujoco "
                        "without continuous)")
    p.add_argument("--noise-levels", default=",".join(NOISE_LEVELS),
                   help=f"comma-separated noise levels, std of q [rad] / qd [rad/s], among {', '.join(NOISE_LEVELS)} "
                        "(default: all)")
    add_plant_engine_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.set_defaults(run=run)


DEFAULT_RATES = ",".join("continuous" if r is None else str(r) for r in RATES)


def parse_rates(text: str) -> tuple:
    """'continuous,1000,500' -> (None, 1000, 500); UsageError naming a bad entry."""
    rates = []
    for part in str(text).split(","):
        part = part.strip()
        if part == "continuous":
            rates.append(None)
            continue
        try:
            DigitalLoop(rate=int(part))
        except (ValueError, TypeError):
            raise UsageError(f"--rates: {part!r} is neither 'continuous' nor a whole number of Hz in [1, {MAX_RATE}]"
                             ) from None
        rates.append(int(part))
    if not rates or len(set(rates)) != len(rates):
        raise UsageError(f"--rates {text!r}: give each rate once")
    return tuple(rates)


def parse_noise_levels(text: str) -> tuple:
    levels = tuple(part.strip() for part in str(text).split(","))
    bad = [lv for lv in levels if lv not in NOISE_LEVELS]
    if bad or len(set(levels)) != len(levels):
        raise UsageError(f"--noise-levels {text!r}: give each of {', '.join(NOISE_LEVELS)} at most once")
    return levels


def cell_statistics(m: dict) -> dict:
    """One cell's numbers from run_rollouts' metrics."""
    settle = np.asarray(m["settle_time"], np.float64)
    tv = m.get("torque_variation")
    return {
        "n": int(settle.size),
        "fraction_settled": float(np.mean(np.isfinite(settle))),
        "n_not_settled": int(np.sum(~np.isfinite(settle))),
        "n_failed": int(np.sum(~np.asarray(m["success"], bool))),
        "mean_ise": float(np.mean(m["ise"])),
        "settle_time_p95": percentile_inf(settle, 95.0),
        "settle_time_worst": float(np.max(settle)),
        "steady_state_error": float(np.mean(m["steady_state_error"])),
        "torque_variation_mean": None if tv is None else float(np.mean(tv)),
    }


def run(args: argparse.Namespace) -> int:
    name, gains = ("sfftac", SFFTACGains()) if args.gains is None else load_params(args.gains)
    u_max = gains.u_max if isinstance(gains, SFFTACGains) else SFFTACGains().u_max  # one limit for all three
    check_horizon(args.t1)
    rates = parse_rates(args.rates)
    noises = parse_noise_levels(args.noise_levels)
    robot = resolve_robot(args)
    if args.plant == "mujoco" and None in rates:
        if args.rates != DEFAULT_RATES:
            raise UsageError("--rates continuous: not with --plant mujoco (MuJoCo steps in discrete time)")
        rates = tuple(r for r in rates if r is not None)
    # The true plant of each rate (the MuJoCo plant's timestep divides the rate's tick), refused before anything
    # is written.
    robots = {r: robot if r is None else true_plant(args, robot, DigitalLoop(rate=r)) for r in rates}
    out = prepare_out_dir(args.out)
    x0s = robot.sample_states(jax.random.PRNGKey(args.seed), args.n)
    spread = PlantSpread(args.plant_spread, args.payload)
    key = jax.random.PRNGKey(args.plant_seed)
    plant_sets = {r: {"nominal": batch_of(robots[r].true_arm, args.n),
                      "uncertain": sample_plants(key, args.n, spread, robots[r].true_arm)} for r in rates}
    shared = SFFTACGains(u_max=u_max)  # the paper's gains and NSFTSMC run at the file's torque limit
    controllers = {"gains": (name, gains), "paper": ("sfftac", shared), "nsftsmc": ("nsftsmc", shared)}
    if args.gains is None:
        del controllers["gains"]
    cells = [(c, r, noise, plants) for c in controllers for r in rates for noise in noises
             for plants in ("nominal", "uncertain") if r is not None or noise == "none"]
    rows = []
    with tqdm(cells, desc="envelope", unit="cell", disable=args.no_progress) as bar:
        for label, rate, noise, plants in bar:
            name, g = controllers[label]
            loop = robots[rate].closed_loop(name, g)
            digital = None if rate is None else DigitalLoop(rate=rate, noise_q=NOISE_LEVELS[noise][0],
                                                            noise_qd=NOISE_LEVELS[noise][1])
            mc = run_rollouts(loop, x0s, args.t1, plants=plant_sets[rate][plants], digital=digital,
                              noise_seed=args.noise_seed, progress=False)
            rows.append({"controller": label, "rate_hz": rate, "noise": noise, "plants": plants,
                         **cell_statistics(mc.metrics)})
    report = {
        "robot": robot.describe(),
        "plant": {f"{r} Hz" if r else "continuous": plant_summary(robots[r]) for r in rates},
        "gains_file": args.gains,
        "gains": to_dict(gains),
        "controllers": {"gains": f"{get_controller(name).label}, {args.gains}", "paper": "SFFTAC, the paper's gains",
                        "nsftsmc": "NSFTSMC, the paper's parameters"},
        "n": args.n, "seed": args.seed, "t1": args.t1, "tol": TOL,
        "plants": {**spread.describe(robot.true_arm), "seed": args.plant_seed},
        "noise_seed": args.noise_seed, "noise_key": "fold_in(PRNGKey(noise_seed), row)",
        "noise_levels": {k: {"q_rad": v[0], "qd_rad_per_s": v[1]} for k, v in NOISE_LEVELS.items()},
        "rows": rows,
    }
    with output_set(out) as stage:  # the three files appear together or not at all
        write_json(stage / "envelope.json", report)
        write_text(stage / "envelope.csv", envelope_csv(rows))
        save_figure(heatmap(rows, rates, noises, list(controllers), args.t1), stage / "envelope.png")
    print(f"wrote {out / 'envelope.json'}, {out / 'envelope.csv'} and {out / 'envelope.png'}")
    return 0


def envelope_csv(rows: list[dict]) -> str:
    def field(v):
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.6g}" if math.isfinite(v) else "inf"
        return str(v)

    lines = [",".join(CSV_COLUMNS)]
    for r in rows:
        lines.append(",".join(field("continuous" if k == "rate_hz" and r[k] is None else r[k]) for k in CSV_COLUMNS))
    return "\n".join(lines) + "\n"


def heatmap(rows: list[dict], rates: tuple, noises: tuple, controllers: list, t1: float):
    """One panel per (controller, plant set): rate by noise level, coloured by the settled fraction and
    annotated with it, the mean ISE, the torque variation and the failed (non-finite) rollouts."""
    from matplotlib.figure import Figure

    plant_sets = ("nominal", "uncertain")
    fig = Figure(figsize=(4.6 * len(controllers), 3.2 * len(plant_sets) + 0.6), layout="constrained")
    axes = fig.subplots(len(plant_sets), len(controllers), squeeze=False)
    index = {(r["controller"], r["rate_hz"], r["noise"], r["plants"]): r for r in rows}
    image = None
    for i, plants in enumerate(plant_sets):
        for j, c in enumerate(controllers):
            ax = axes[i, j]
            grid = np.full((len(rates), len(noises)), np.nan)
            for a, rate in enumerate(rates):
                for b, noise in enumerate(noises):
                    r = index.get((c, rate, noise, plants))
                    if r is None:
                        continue
                    grid[a, b] = r["fraction_settled"]
                    tv = "" if r["torque_variation_mean"] is None else f"\nTV {r['torque_variation_mean']:.3g}"
                    failed = f"\n{r['n_failed']} failed" if r["n_failed"] else ""
                    ax.text(b, a, f"{100 * r['fraction_settled']:.0f} %\nISE {r['mean_ise']:.3g}{tv}{failed}",
                            ha="center", va="center", fontsize=6.5)
            image = ax.imshow(grid, vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
            ax.set_xticks(range(len(noises)), list(noises), fontsize=7)
            ax.set_yticks(range(len(rates)), ["cont." if r is None else f"{r} Hz" for r in rates], fontsize=7)
            ax.set_title(f"{c}, {plants} plant{'s' if plants == 'uncertain' else ''}", fontsize=9)
            if i == len(plant_sets) - 1:
                ax.set_xlabel("noise std: q [rad] / qd [rad/s]", fontsize=8)
    fig.colorbar(image, ax=axes, shrink=0.6, label=f"fraction settled at {TOL:g} rad within {t1:g} s")
    fig.suptitle("Deployment envelope (TV: torque variation, N m / s)", fontsize=10)
    return fig
