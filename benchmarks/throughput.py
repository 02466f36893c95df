"""Forward Monte-Carlo throughput of the paper's closed loop against batch size, on 1 device and on all.

    python -m benchmarks.throughput [--batch-sizes 1,8,64,512,1024,8192] [--t1 10] [--devices 1,all]
                                    [--solver accurate|fast] [--engine queue|map] [--lanes L,L]
                                    [--chunk N] [--repeats 3]
                                    [--out FILE.json]

Every rollout is the paper's loop (SFFTAC, paper gains, disturbance and saturation on) from initial
states of the Monte-Carlo default distribution, through the project's Monte-Carlo function
`sfftac_jax.montecarlo.run_rollouts` (rollouts reduced to their metrics inside the compiled
function, sharded over the devices). Compile time (trace + lower + XLA compile, once per call) is
reported apart from the run time. --engine picks run_rollouts' engine: queue (the default: lanes
rollouts in flight per device, refilled as they end) or map (lax.map of diffrax's own solve, lanes
vmapped at a time). --lanes sets how many rollouts each device vmaps together (default: run_rollouts'
choice on a CPU: a quarter of each device's block, at most 64, for the queue; 1 for map).
"""

import argparse

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sfftac_jax.cli import positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402

from .common import (  # noqa: E402
    add_common_args,
    check_out,
    horizon,
    int_list,
    lanes_list,
    refuse_for_fixed_step,
    rollouts,
    save,
    script,
    script_parser,
    solver_from_args,
    table,
)


def device_counts(text: str) -> list[int]:
    """'1,all' -> [1, len(jax.devices())]."""
    counts = []
    for part in text.split(","):
        part = part.strip()
        n = len(jax.devices()) if part == "all" else int_list(part)[0]
        if n > len(jax.devices()):
            raise argparse.ArgumentTypeError(f"{n} devices requested, {len(jax.devices())} available")
        if n not in counts:
            counts.append(n)
    return counts


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("throughput", __doc__)
    p.add_argument("--batch-sizes", type=int_list, default=[1, 8, 64, 512, 1024, 8192], metavar="B,B,...",
                   help="numbers of rollouts per call (default 1,8,64,512,1024,8192)")
    p.add_argument("--t1", type=horizon, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--devices", type=device_counts, default=None, metavar="N,all",
                   help="device counts to compare (default 1,all)")
    p.add_argument("--solver", choices=("accurate", "fast"), default="accurate", help="default: accurate")
    p.add_argument("--chunk", type=positive_int, default=None,
                   help="rollouts per compiled call, over all devices (default: the whole batch)")
    p.add_argument("--pi", action="store_true",
                   help="PI step-size control (pcoeff 0.4, icoeff 0.3) instead of ACCURATE's I control")
    p.add_argument("--engine", choices=("queue", "map"), default="queue",
                   help="run_rollouts' engine: queue (default, lanes refilled as rollouts end) or map (lax.map)")
    p.add_argument("--lanes", type=lanes_list, default=[None], metavar="L,L",
                   help="rollouts vmapped together per device, a list; 'default' = run_rollouts' choice")
    p.add_argument("--budget", type=positive_float, default=120.0,
                   help="stop repeating a configuration once its runs took this many seconds (default 120)")
    add_common_args(p, "throughput")
    return p


@script
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    refuse_for_fixed_step(parser, args.solver, "--pi", args.pi)
    devices = args.devices or device_counts("1,all")
    out = check_out(args.out)
    solver = solver_from_args(args.solver, pi=args.pi)
    loop = paper_closed_loop()
    x0_all = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), max(args.batch_sizes)))

    rows = []
    configs = [(b, d, la) for b in args.batch_sizes for d in devices for la in args.lanes]
    for batch, n_dev, lanes in tqdm(configs, desc="throughput", unit="config"):
        x0s = x0_all[:batch]
        runs, spent = [], 0.0
        while len(runs) < args.repeats and (not runs or spent < args.budget):
            runs.append(rollouts(args.engine, loop, x0s, args.t1, solver, n_dev, args.chunk, lanes, desc=f"B={batch}"))
            spent += runs[-1].run_s
        times = [r.run_s for r in runs]
        best = min(times)
        rows.append({
            "batch": batch,
            "devices": n_dev,
            "lanes": runs[0].lanes,
            "chunk": runs[0].chunk,
            "compile_s": [r.compile_s for r in runs],
            "min_compile_s": min(r.compile_s for r in runs),
            "run_s": times,
            "best_s": best,
            "rollouts_per_s": batch / best,
            "ms_per_rollout": 1e3 * best / batch,
            "all_success": bool(np.all(runs[0].metrics["success"])),
        })
    print(table(rows, [("batch", "batch", "d"), ("devices", "devices", "d"), ("lanes", "lanes", "d"),
                       ("min_compile_s", "compile s", ".1f"),
                       ("best_s", "run s (best)", ".3f"), ("rollouts_per_s", "rollouts/s", ".1f"),
                       ("ms_per_rollout", "ms/rollout", ".2f"), ("all_success", "ok", "")]))
    config = {"t1": args.t1, "solver": args.solver, "pi": args.pi, "engine": args.engine, "chunk": args.chunk,
              "lanes": ",".join("default" if la is None else str(la) for la in args.lanes), "seed": args.seed,
              "repeats": args.repeats, "budget_s": args.budget, "batch_sizes": args.batch_sizes, "devices": devices,
              "loop": "paper SFFTAC, paper gains, disturbance and saturation on"}
    save(out, "throughput", config, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
