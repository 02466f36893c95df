"""`python -m tuning.independent --gains FILE --out DIR`: the tuner's targets on states nothing has seen.

The tuner's held-out set is also its selection set: the best-so-far gains are the iterate of lowest held-out
cost, so the report's numbers on that set are those of the selection, and on 64 states a percentile moves
by a tenth of a second from one draw to the next. This command draws --n fresh initial states (--seed) and
true plants (--plant-seed), which neither the training nor the selection saw, and checks every target of the
tuner's report on them with the report's own definitions (`tuning.evaluation.targets`: the continuous loop,
nominal plant and uncertain plants; `tuning.deployment.deployment_targets`: each digital condition of
`tuning.deployment.CONDITIONS`, with sensor noise keyed by --noise-seed, the same rows and noise for every
controller). The reference is the paper's gains (the tuner's default start) and, for the nominal p95,
NSFTSMC with the paper's parameters. Each ratio and percentile gets a bootstrap 90 % interval over the
states (paired: the same resampled rows for both controllers). Two-link arm, SFFTAC gains.

Writes DIR/targets.json (atomically; fields in docs/tuning.md) and prints one line per target.
"""

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import argparse  # noqa: E402
import math  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import (  # noqa: E402
    add_plant_arguments,
    positive_float,
    positive_int,
    run_reporting_errors,
    seed_int,
)
from sfftac_jax.controllers import load_params  # noqa: E402
from sfftac_jax.gains import SFFTACGains  # noqa: E402
from sfftac_jax.io import prepare_out_dir, write_json  # noqa: E402
from sfftac_jax.montecarlo import percentile_inf  # noqa: E402
from sfftac_jax.parameters import to_dict  # noqa: E402
from sfftac_jax.robots import get_robot  # noqa: E402
from sfftac_jax.simulate import SAVE_DT, save_grid  # noqa: E402
from sfftac_jax.uncertainty import PlantSpread, batch_of, sample_plants  # noqa: E402

from . import deployment, heldout  # noqa: E402
from .evaluation import score_targets  # noqa: E402
from .objective import CostWeights  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tuning.independent",
        description=(
            "Check the tuner's targets (the report's, same definitions) for SFFTAC gains on fresh initial states "
            "and plants, against the paper's gains and NSFTSMC, with bootstrap 90 %% intervals; continuous loop "
            "and every deployment condition. Writes DIR/targets.json (docs/tuning.md)."
        ),
    )
    p.add_argument("--gains", required=True, metavar="FILE.json", help="the SFFTAC gains to check (docs/metrics.md)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.add_argument("--n", type=positive_int, default=1024, help="fresh initial states (default 1024)")
    p.add_argument("--seed", type=seed_int, default=5000,
                   help="their seed (default 5000; the tuner's training uses 0.., its held-out set 1000)")
    p.add_argument("--plant-seed", type=seed_int, default=6000, help="seed of the uncertain plants (6000)")
    p.add_argument("--noise-seed", type=seed_int, default=7000, help="seed of the digital conditions' noise (7000)")
    p.add_argument("--t1", type=positive_float, default=heldout.HELDOUT_T1, help="horizon [s] (10, the report's)")
    p.add_argument("--bootstrap", type=positive_int, default=2000, help="bootstrap resamples (2000)")
    add_plant_arguments(p, spread=0.2, payload="0:0.5")
    return p


def _interval(stat, rows: int, resamples: int, rng) -> list[float]:
    """5th and 95th percentiles of stat(idx) over `resamples` bootstrap draws of `rows` row indices (no
    interpolation, so that a never-settled row's inf stays inf)."""
    values = np.array([stat(rng.integers(0, rows, rows)) for _ in range(resamples)], np.float64)
    return [float(np.percentile(values, 5, method="lower")), float(np.percentile(values, 95, method="higher"))]


def add_intervals(found: dict, metrics: dict, resamples: int, seed: int = 0) -> None:
    """Add "interval90" to every ratio and percentile target of `found` (in place) from the per-row metrics
    {label: {set or (condition, set): metrics}} its statistics came from; the nominal p95 target also gets
    NSFTSMC's ("nsftsmc_interval90")."""
    rng = np.random.default_rng(seed)
    after, before = metrics["after"], metrics["before"]

    def ratio(key, a, b):
        num, den = np.asarray(a[key], np.float64), np.asarray(b[key], np.float64)
        return lambda i: float(num[i].mean() / den[i].mean())

    def p95(m):
        s = np.asarray(m["settle_time"], np.float64)
        s = np.where(np.isnan(s), np.inf, s)
        return lambda i: percentile_inf(s[i], 95.0)

    stats = {"nominal_settle_time_p95_no_worse_than_nsftsmc": p95(after["nominal"])}
    for name in ("nominal", "uncertain"):
        if name not in after:
            continue
        stats[f"{name}_mean_ise_ratio"] = ratio("ise", after[name], before[name])
        for cond in deployment.CONDITIONS:
            a, b = after[(cond, name)], before[(cond, name)]
            stats[f"{cond}_{name}_mean_ise_ratio"] = ratio("ise", a, b)
            stats[f"{cond}_{name}_torque_variation_ratio"] = ratio("torque_variation", a, b)
    if "uncertain" in after:
        stats["uncertain_settle_time_p95_at_most_4.5s"] = p95(after["uncertain"])
    rows = len(np.asarray(after["nominal"]["ise"]))
    for name, stat in stats.items():
        if name in found:
            found[name]["interval90"] = _interval(stat, rows, resamples, rng)
    key = "nominal_settle_time_p95_no_worse_than_nsftsmc"
    found[key]["nsftsmc_interval90"] = _interval(p95(metrics["nsftsmc"]["nominal"]), rows, resamples, rng)


def run(args: argparse.Namespace) -> int:
    _, after = load_params(args.gains, "sfftac")
    try:
        save_grid(args.t1, SAVE_DT)
    except ValueError as e:
        raise ValueError(f"--t1: {e}") from None
    out = prepare_out_dir(args.out)
    robot = get_robot("two-link")
    x0s = heldout.heldout_states(args.seed, args.n)
    spread = PlantSpread(args.plant_spread, args.payload)
    sets = {"nominal": (x0s, batch_of(robot.true_arm, args.n))}
    if not spread.is_nominal:
        sets["uncertain"] = (x0s, sample_plants(jax.random.PRNGKey(args.plant_seed), args.n, spread, robot.true_arm))
    u_max = float(after.u_max)
    paper = SFFTACGains(u_max=u_max)  # the paper's gains at the checked gains' torque limit (and NSFTSMC's)
    stats, found, metrics = score_targets("two-link", "sfftac", paper, after, sets, args.t1, args.noise_seed, u_max,
                                          CostWeights(), desc="independent check")
    add_intervals(found, metrics, args.bootstrap)
    met = sum(t["met"] for t in found.values())
    write_json(out / "targets.json", {
        "gains_file": str(args.gains), "gains": to_dict(after),
        "states": {"n": args.n, "seed": args.seed, "distribution": "two-link default: q U[-pi, pi]^2, qd U[-1, 1]^2"},
        "plants": {**spread.describe(robot.true_arm), "seed": args.plant_seed} if "uncertain" in sets else None,
        "noise_seed": args.noise_seed, "t1": args.t1, "bootstrap": args.bootstrap,
        "conditions": {k: d.describe() for k, d in deployment.CONDITIONS.items()},
        "statistics": {label: {("continuous" if c is None else c): s for c, s in st.items()}
                       for label, st in stats.items()},
        "targets": found, "met": met, "of": len(found),
    })
    for name, t in found.items():
        shown = {k: v for k, v in t.items() if k != "met" and not isinstance(v, (list, dict))}
        lo, hi = t.get("interval90", (math.nan, math.nan))
        extra = f" (90 % interval {lo:.4g}-{hi:.4g})" if math.isfinite(hi) else ""
        print(f"{'met   ' if t['met'] else 'MISSED'} {name}: "
              + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in shown.items()) + extra)
    print(f"{met} of {len(found)} targets met on {args.n} fresh states; wrote {out / 'targets.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting_errors(run, args)


if __name__ == "__main__":
    raise SystemExit(main())
