"""One tuner step on an arm: compile and run time of the batch cost and of its value and gradient.

    python -m benchmarks.tuner_step [--robot puma560] [--loop digital|continuous] [--rows 6] [--horizon 2]
                                    [--variants current,lapack,inline-rk4] [--repeats 3] [--out FILE.json]

The tuner's own functions (`tuning.objective.candidate_costs` for the forward pass, `batch_gradient` for the
forward-mode value and gradient) at the paper's gains, on `--rows` random states of the robot each on its
nominal true plant, with the tuner's default cost on the chosen loop (digital: its 1 kHz loop with sensor noise).
Compile is the first call's time less the best repeat's. Each variant runs in a fresh process, so that no
compiled program is shared: `current`, the code as it is; `lapack`, every arm's `solve_mass` by
`jnp.linalg.solve` (before `plant.spd_solve`); `inline-rk4`, the digital loop's RK4 stages written out for
every arm (before they became a loop for arms without closed-form dynamics).
"""

import argparse
import json
import subprocess
import sys
import time

from .common import add_common_args, check_out, choice_list, horizon, positive_int, save, script, script_parser, table

VARIANTS = ("current", "lapack", "inline-rk4")


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("tuner_step", __doc__)
    p.add_argument("--robot", default="puma560", help="a registered robot or a URDF path (default puma560)")
    p.add_argument("--loop", choices=("digital", "continuous"), default="digital", help="default digital")
    p.add_argument("--rows", type=positive_int, default=6, help="(state, plant) rows in the batch (default 6)")
    p.add_argument("--horizon", type=horizon, default=2.0, help="t1 [s], a multiple of 0.01 (default 2)")
    p.add_argument("--variants", type=choice_list(VARIANTS, "variant"), default=list(VARIANTS), metavar="V,V,...",
                   help=f"any of {','.join(VARIANTS)} (default all)")
    p.add_argument("--one", choices=VARIANTS, help=argparse.SUPPRESS)  # the child process of one variant
    add_common_args(p, "tuner_step")
    return p


def run_one(args) -> list[dict]:
    """Time the forward pass and the gradient in this process, with `args.one`'s code."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import sfftac_jax.plant as plant
    from sfftac_jax.gains import SFFTACGains
    from sfftac_jax.robots import get_robot
    from sfftac_jax.uncertainty import batch_of
    from tuning.objective import CostWeights, batch_gradient, candidate_costs
    from tuning.optimize_gains import build_parser as tuner_parser
    from tuning.optimize_gains import cost_weights
    from tuning.params import Reparam

    if args.one == "lapack":
        plant.AbstractManipulator.solve_mass = lambda self, M, b: jnp.linalg.solve(M, b)
    if args.one == "inline-rk4":
        type(get_robot(args.robot).true_arm).closed_form = True  # the written-out stages
    robot = get_robot(args.robot)
    loop = robot.closed_loop("sfftac")
    reparam = Reparam(SFFTACGains())
    theta = reparam.start()
    x0s = np.asarray(robot.sample_states(jax.random.PRNGKey(args.seed), args.rows))
    batch = (x0s, batch_of(robot.true_arm, args.rows))
    if args.loop == "digital":
        weights = cost_weights(tuner_parser().parse_args(["--robot", args.robot]))
        batch = (*batch, np.arange(args.rows))
    else:
        weights = CostWeights()
    rows = []
    for part, fn in (("forward", lambda: candidate_costs(theta[None], reparam, batch, args.horizon, weights, loop)[0]),
                     ("value and gradient", lambda: batch_gradient(theta, reparam, batch, args.horizon, weights,
                                                                   loop).cost)):
        start = time.perf_counter()
        value = fn()
        first = time.perf_counter() - start
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            value = fn()
            times.append(time.perf_counter() - start)
        rows.append({"variant": args.one, "part": part, "compile_s": first - min(times), "run_s": times,
                     "best_s": min(times), "value": float(value)})
    return rows


@script
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.one:
        print(json.dumps(run_one(args)))
        return 0
    from sfftac_jax.robots import get_robot

    get_robot(args.robot)  # a bad name stops here, in one line, before a child process is started
    out = check_out(args.out)
    rows = []
    for variant in args.variants:
        cmd = [sys.executable, "-m", "benchmarks.tuner_step", "--one", variant, "--robot", args.robot, "--loop",
               args.loop, "--rows", str(args.rows), "--horizon", str(args.horizon), "--repeats", str(args.repeats),
               "--seed", str(args.seed)]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            print(done.stderr.strip().splitlines()[-1], file=sys.stderr)
            return 2
        rows += json.loads(done.stdout.strip().splitlines()[-1])
        print(table(rows[-2:], [("variant", "variant", ""), ("part", "part", ""), ("compile_s", "compile s", ".1f"),
                                ("best_s", "run s", ".3f"), ("value", "cost", ".8g")]), flush=True)
    config = {k: v for k, v in vars(args).items() if k not in ("out", "one")}
    save(out, "tuner_step", config, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
