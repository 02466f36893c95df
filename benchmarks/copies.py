"""One initial state in every lane: how far round-off alone moves a rollout's metrics.

    python -m benchmarks.copies [--seed 1] [--row 781] [--copies 128] [--tier stiff] [--rtol R] [--lanes 64]

Row --row of the default distribution's states (seed --seed, --n of them) runs --copies times through the work
queue at once (paper gains, SFFTAC, 10 s). Every copy solves the same problem with the same solver, so any
spread between them is round-off: XLA vectorises a batch in registers of several lanes and handles what is
left over otherwise, so a copy's arithmetic differs in the last bits with its position in the batch, and the
step-size control and the loop's dynamics amplify that. The same state is also solved once by Tsit5 at
rtol = atol = 1e-11, the reference. Writes the distinct ISE values, how many copies gave each, their relative
distance from the reference, the settling times and q(t1) spread to benchmarks/results/copies.json.

Why: benchmarks.validate_tier compares each state's ISE with ACCURATE's at 1e-4 relative. If one state's ISE
moves by more than that with its position in the batch, whether a tier passes depends on round-off.
"""

import argparse
import dataclasses

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import int_type, positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.montecarlo import run_rollouts  # noqa: E402

from .common import (  # noqa: E402
    SOLVERS,
    add_common_args,
    check_out,
    refuse_for_fixed_step,
    save,
    script,
    script_parser,
    solver_from_args,
)

REFERENCE_RTOL = 1e-11


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("copies", __doc__)
    p.add_argument("--n", type=positive_int, default=1024, help="states drawn (default 1024, as validate_tier)")
    p.add_argument("--row", type=int_type(0, 2**53, "in [0, 2^53]"), default=781,
                   help="which of them to copy (default 781, the worst ISE of validate_tier --seed 1)")
    p.add_argument("--copies", type=positive_int, default=128, help="copies in the batch (default 128)")
    p.add_argument("--tier", choices=sorted(SOLVERS), default="stiff", help="solver tier (default stiff)")
    p.add_argument("--rtol", type=positive_float, default=None, help="rtol = atol of the tier (default its own)")
    p.add_argument("--lanes", type=positive_int, default=None, help="queue lanes per device (default the queue's)")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s] (default 10)")
    add_common_args(p, "copies")
    p.set_defaults(seed=1)
    return p


@script
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0 <= args.row < args.n:
        parser.error(f"--row must lie in 0..{args.n - 1}, got {args.row}")
    refuse_for_fixed_step(parser, args.tier, "--rtol", args.rtol is not None)
    out = check_out(args.out)
    x0 = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), args.n))[args.row]
    loop = paper_closed_loop("sfftac")
    solver = solver_from_args(args.tier, rtol=args.rtol)
    mc = run_rollouts(loop, np.repeat(x0[None], args.copies, 0), args.t1, solver=solver, lanes=args.lanes,
                      desc=f"{args.copies} copies")
    tight = dataclasses.replace(SOLVERS["accurate"], rtol=REFERENCE_RTOL, atol=REFERENCE_RTOL)
    ref = run_rollouts(loop, x0[None], args.t1, solver=tight, progress=False).metrics
    ise, ise_ref = np.asarray(mc.metrics["ise"]), float(ref["ise"][0])
    values, first, counts = np.unique(ise, return_index=True, return_counts=True)
    final = np.asarray(mc.metrics["final_error"])
    result = {
        "x0": x0.tolist(),
        "ise_reference": ise_ref,
        "ise_values": [
            {"ise": float(v), "copies": int(c), "first_copy": int(i), "rel_to_reference": float(v / ise_ref - 1)}
            for v, i, c in zip(values, first, counts, strict=True)
        ],
        "ise_rel_spread": float(values.max() / values.min() - 1),
        "settle_times": sorted({float(s) for s in np.asarray(mc.metrics["settle_time"])}),
        "settle_time_reference": float(ref["settle_time"][0]),
        "final_q_spread": float(np.abs(final - final[0]).max()),
        "tier_rtol": solver.rtol if solver.adaptive else None,
        "lanes": mc.lanes,
    }
    for v in result["ise_values"]:
        print(f"ISE {v['ise']:.9f} in {v['copies']:4d} copies (first {v['first_copy']}), "
              f"{v['rel_to_reference']:+.2e} from the reference {ise_ref:.9f}")
    print(f"spread between copies: ISE {result['ise_rel_spread']:.2e} relative, "
          f"q(t1) {result['final_q_spread']:.1e} rad; settling times {result['settle_times']} "
          f"(reference {result['settle_time_reference']})")
    config = {k: v for k, v in vars(args).items() if k != "out"}
    save(out, "copies", config, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
