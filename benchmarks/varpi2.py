"""What rho's boundary layer varpi2 does to the steady-state error under model error.

    python -m benchmarks.varpi2 [--gains paper,tuning/tuned_gains.json] [--varpi2 0.001,0.03,0.1,0.3]
                                [--n 32] [--out FILE.json]

For each gains point and each varpi2 (the other gains held), the tuner's held-out evaluation
(`tuning.heldout.evaluate`: ACCURATE, 10 s) of the first --n held-out states (seed 1000) on the nominal
true plant and on the held-out plants (seed 2000, plant spread 0.2, payload 0:0.5): mean ISE, p95
settling time, steady-state error and rollouts never settled. Writes the table and
benchmarks/results/varpi2.json.
"""

import time

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import jax  # noqa: E402

from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.gains import SFFTACGains, gains_to_dict, load_gains  # noqa: E402
from sfftac_jax.plant import paper_true_arm  # noqa: E402
from sfftac_jax.uncertainty import PlantSpread, batch_of, sample_plants  # noqa: E402
from tuning import heldout  # noqa: E402
from tuning.objective import CostWeights  # noqa: E402

from .common import RESULTS_DIR, positive_int, save, script, script_parser, table  # noqa: E402


@script
def main(argv=None) -> int:
    p = script_parser("varpi2", __doc__)
    p.add_argument("--gains", default="paper,tuning/tuned_gains.json", help="comma-separated: 'paper' or gains files")
    p.add_argument("--varpi2", default="0.001,0.03,0.1,0.3", help="comma-separated varpi2 values")
    p.add_argument("--n", type=positive_int, default=32, help="held-out states (the first n of seed 1000)")
    p.add_argument("--out", default=str(RESULTS_DIR / "varpi2.json"), metavar="FILE.json")
    args = p.parse_args(argv)
    try:
        points = {g: SFFTACGains() if g == "paper" else load_gains(g) for g in args.gains.split(",")}
        values = [float(v) for v in args.varpi2.split(",")]
    except ValueError as e:
        p.error(str(e))
    x0s = heldout.heldout_states(1000, 64)[: args.n]
    plants = sample_plants(jax.random.PRNGKey(2000), 64, PlantSpread(0.2, (0.0, 0.5)))
    plants = jax.tree.map(lambda a: a[: args.n], plants)
    sets = {"nominal": (x0s, batch_of(paper_true_arm(), len(x0s))), "uncertain": (x0s, plants)}
    rows = []
    for name, gains in points.items():
        for varpi2 in values:
            g = SFFTACGains(**{**gains_to_dict(gains), "varpi2": varpi2})
            row = {"gains": name, "varpi2": varpi2}
            start = time.perf_counter()
            for set_name, batch in sets.items():
                stats = heldout.statistics(heldout.evaluate(paper_closed_loop("sfftac", g), batch), CostWeights())
                for key in ("mean_ise", "settle_time_p95", "steady_state_error", "n_not_settled"):
                    row[f"{set_name}_{key}"] = stats[key]
            row["wall_s"] = time.perf_counter() - start
            rows.append(row)
            print(row, flush=True)
    cols = [("gains", "gains", ""), ("varpi2", "varpi2", "g")]
    for s in sets:
        cols += [(f"{s}_mean_ise", f"{s} ISE", ".4g"), (f"{s}_settle_time_p95", "p95 s", ".3g"),
                 (f"{s}_steady_state_error", "SSE rad", ".2e"), (f"{s}_n_not_settled", "unsettled", "d")]
    print(table(rows, cols + [("wall_s", "wall s", ".0f")]))
    save(args.out, "varpi2", {"n": args.n, "gains": args.gains, "varpi2": values}, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
