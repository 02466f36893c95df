"""Does a cheaper solver tier reproduce ACCURATE's Monte-Carlo statistics? The check behind `--solver stiff`.

    python -m benchmarks.validate_tier [--tier stiff] [--rtols 1e-6,1e-7] [--n 1024] [--seed 1]
                                       [--controllers sfftac,nsftsmc] [--pi] [--gains FILE.json]

The same states of the default distribution (paper gains unless --gains, 10 s, disturbance and saturation on) run
through `sfftac_jax.montecarlo.run_rollouts` with ACCURATE and with --tier. The tier passes if every rollout succeeds,
the settling time (0.01 rad, 0.01 s grid) is identical for at least --settle-fraction (99.5 %) of the states,
every ISE is within --ise-rtol (1e-4) of ACCURATE's, and every final q is within --tol-final (1e-6 rad) of
ACCURATE's, for every controller. --rtols checks the tier at several tolerances (rtol = atol) against one
ACCURATE run. Writes benchmarks/results/validate_tier.json; exit 0 if the tier passes at some tolerance (the
JSON names them), 1 if not (it says where it missed), 2 on bad input.
"""

import argparse

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.gains import GainsError, load_gains  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.montecarlo import run_rollouts  # noqa: E402

from .common import (  # noqa: E402
    SOLVERS,
    add_common_args,
    check_out,
    float_list,
    refuse_for_fixed_step,
    save,
    script,
    script_parser,
    solver_from_args,
    table,
)


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("validate_tier", __doc__)
    p.add_argument("--tier", choices=sorted(k for k in SOLVERS if k != "accurate"), default="stiff",
                   help="the tier checked against ACCURATE (default stiff)")
    p.add_argument("--rtols", type=float_list, default=None,
                   help="rtol = atol values of the tier to check, against one ACCURATE run (default: the tier's own)")
    p.add_argument("--pi", action="store_true",
                   help="the tier with PI step-size control (pcoeff 0.4, icoeff 0.3; STIFF's until 2026-12-24) "
                        "instead of its own")
    p.add_argument("--gains", metavar="FILE.json", default=None,
                   help="SFFTAC gains JSON (docs/metrics.md; default the paper's); NSFTSMC takes only its u_max")
    p.add_argument("--n", type=positive_int, default=1024, help="initial states (default 1024)")
    p.add_argument("--controllers", default="sfftac,nsftsmc", help="comma-separated (default sfftac,nsftsmc)")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--settle-fraction", type=positive_float, default=0.995,
                   help="least fraction of identical settling times (default 0.995)")
    p.add_argument("--ise-rtol", type=positive_float, default=1e-4, help="largest relative ISE difference (1e-4)")
    p.add_argument("--tol-final", type=positive_float, default=1e-6, help="largest |dq(t1)| [rad] (default 1e-6)")
    add_common_args(p, "validate_tier")
    p.set_defaults(seed=1)
    return p


ISE_TAIL = (1e-5, 3e-5, 5e-5, 1e-4)
"""Relative ISE differences whose counts of states every row reports."""


def compare(ref: dict, tier: dict, args) -> dict:
    """Per-state agreement of the tier's metrics with ACCURATE's, and the verdict."""
    same = ref["settle_time"] == tier["settle_time"]
    ise_rel = np.abs(tier["ise"] / ref["ise"] - 1.0)
    dq = np.abs(np.asarray(tier["final_error"]) - np.asarray(ref["final_error"])).max(axis=1)
    with np.errstate(invalid="ignore"):  # inf - inf where both never settle: `same` masks it
        diff = np.abs(tier["settle_time"] - ref["settle_time"])
    result = {
        "all_success": bool(np.all(ref["success"]) and np.all(tier["success"])),
        "settle_identical_fraction": float(same.mean()),
        "settle_max_difference_s": float(np.nanmax(np.where(same, 0.0, diff))),
        "settle_different_states": np.flatnonzero(~same).tolist(),
        "ise_max_rel_difference": float(ise_rel.max()),
        "ise_rel_p99": float(np.percentile(ise_rel, 99)),
        # The criterion reads the worst state, which is a rare outlier whose size moves with round-off (even
        # with the state's lane in the batch: benchmarks.copies); the counts show the tail behind it.
        "ise_worst_states": np.argsort(ise_rel)[::-1][:3].tolist(),
        "ise_rel_states_above": {f"{th:g}": int(np.sum(ise_rel > th)) for th in ISE_TAIL},
        "final_q_max_difference": float(dq.max()),
    }
    result["passes"] = bool(result["all_success"] and result["settle_identical_fraction"] >= args.settle_fraction
                            and result["ise_max_rel_difference"] <= args.ise_rtol
                            and result["final_q_max_difference"] <= args.tol_final)
    return result


@script
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    if not controllers or any(c not in ("sfftac", "nsftsmc") for c in controllers):
        parser.error(f"--controllers {args.controllers!r}: choose from sfftac, nsftsmc")
    refuse_for_fixed_step(parser, args.tier, "--rtols", args.rtols)
    refuse_for_fixed_step(parser, args.tier, "--pi", args.pi)
    try:
        gains = None if args.gains is None else load_gains(args.gains)
    except GainsError as e:
        parser.error(str(e))
    out = check_out(args.out)
    x0s = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), args.n))
    rows = []
    rtols = args.rtols or [SOLVERS[args.tier].rtol]  # [None] for a fixed-step tier
    for name in controllers:
        loop = paper_closed_loop(name, gains)
        accurate = run_rollouts(loop, x0s, args.t1, solver=SOLVERS["accurate"], desc=f"{name} accurate")
        for rtol in rtols:
            tier = run_rollouts(loop, x0s, args.t1, solver=solver_from_args(args.tier, rtol=rtol, pi=args.pi),
                                desc=f"{name} {args.tier}" + ("" if rtol is None else f" {rtol:g}"))
            row = {"controller": name, "tier": args.tier, "rtol": rtol, "pi": args.pi,
                   **compare(accurate.metrics, tier.metrics, args)}
            for key, mc in (("accurate", accurate), ("tier", tier)):
                row[f"{key}_run_s"] = mc.run_s
                row[f"{key}_compile_s"] = mc.compile_s
                row[f"{key}_rollouts_per_s"] = mc.rollouts_per_s
            row["speedup"] = row["tier_rollouts_per_s"] / row["accurate_rollouts_per_s"]
            rows.append(row)
    print(table(rows, [("controller", "controller", ""), ("rtol", "rtol", "g"),
                       ("settle_identical_fraction", "settle identical", ".4f"),
                       ("settle_max_difference_s", "max diff s", ".2f"), ("ise_max_rel_difference", "ISE rel", ".1e"),
                       ("final_q_max_difference", "|dq(t1)|", ".1e"), ("speedup", f"{args.tier} x", ".2f"),
                       ("passes", "passes", "")]))
    passing = [rtol for rtol in rtols if all(r["passes"] for r in rows if r["rtol"] == rtol)]
    passes = bool(passing)
    config = {k: v for k, v in vars(args).items() if k != "out"}
    save(out, "validate_tier", config, rows, passes=passes, passing_rtols=passing,
         loosest_passing_rtol=max(passing) if passing else None)
    if not passes:
        at = "its fixed step" if rtols == [None] else f"any of {rtols}"
        print(f"TIER {args.tier!r} DOES NOT REPRODUCE ACCURATE's statistics at {at}; see {out}")
        return 1
    at = "its fixed step" if passing == [None] else f"rtol = atol = {', '.join(f'{r:g}' for r in passing)}"
    print(f"tier {args.tier!r} passes at {at}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
