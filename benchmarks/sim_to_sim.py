"""The sim-to-sim gap: the same gains on the project's own plant and on MuJoCo, and which effect explains it.

    python -m benchmarks.sim_to_sim [--robot panda] [--controllers sfftac,ct-pid] [--gains A.json,B.json]
                                    [--n 64] [--t1 10] [--rate 1000] [--seed 0] [--out FILE.json]

For each controller (its defaults, or the --gains file that names it), the same --n initial states (the robot's
default distribution, --seed) on the nominal plant, the digital loop at --rate without sensor noise, on:
the project's own plant (adam's rigid-body terms and the armature, RK4 substeps); MuJoCo as shipped (the same
bodies and armature, plus damping, friction loss and joint limits, implicitfast at 1 ms); MuJoCo with each of
these four switched off in turn, and with the three the project's plant lacks all off ("without all three");
MuJoCo's Euler and RK4 integrators; and a 0.25 ms timestep. Per variant: mean ISE, settling time p50 / p95
(0.01 rad), the count that never settles, mean steady-state error and torque variation.
Writes the table and benchmarks/results/sim_to_sim_ROBOT.json.
"""

import dataclasses
import time
from pathlib import Path

from sfftac_jax.devices import prefer_mjx_compiles

prefer_mjx_compiles(["--plant", "mujoco"])  # before JAX starts (benchmarks.common starts it on every core)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import UsageError, controller_list, int_type  # noqa: E402
from sfftac_jax.controllers import load_params  # noqa: E402
from sfftac_jax.digital import DigitalLoop  # noqa: E402
from sfftac_jax.montecarlo import percentile_inf, run_rollouts  # noqa: E402
from sfftac_jax.mujoco_plant import MuJoCoError, MuJoCoSettings, mujoco_arm  # noqa: E402
from sfftac_jax.robots import get_robot  # noqa: E402
from sfftac_jax.uncertainty import batch_of  # noqa: E402

from .common import RESULTS_DIR, check_out, horizon, positive_int, save, script, script_parser, seed_int, table  # noqa: E402, I001

VARIANTS = {
    "own plant": None,
    "MuJoCo": MuJoCoSettings(),
    "  without armature": MuJoCoSettings(armature=False),
    "  without damping": MuJoCoSettings(damping=False),
    "  without friction loss": MuJoCoSettings(frictionloss=False),
    "  without joint limits": MuJoCoSettings(limits=False),
    "  without all three": MuJoCoSettings(damping=False, frictionloss=False, limits=False),
    "  Euler": MuJoCoSettings(integrator="euler"),
    "  RK4": MuJoCoSettings(integrator="rk4"),
    "  timestep 0.25 ms": MuJoCoSettings(timestep=0.00025),
}
"""The plants compared, by their label in the table (indented: the shipped MuJoCo plant with one change)."""

COLUMNS = [("controller", "controller", ""), ("plant", "plant", ""), ("mean_ise", "mean ISE", ".4g"),
           ("settle_p50", "settle p50 [s]", ".3f"), ("settle_p95", "settle p95 [s]", ".3f"),
           ("unsettled", "unsettled", "d"), ("steady_state_error", "steady-state err [rad]", ".3g"),
           ("torque_variation", "TV [N m/s]", ".4g"), ("run_s", "run [s]", ".1f")]


def main(argv: list[str] | None = None) -> int:
    p = script_parser("sim_to_sim", __doc__)
    p.add_argument("--robot", default="panda", choices=("panda", "ur5e"), help="the arm (default panda)")
    p.add_argument("--controllers", type=controller_list, default=("sfftac", "ct-pid"),
                   help="controllers, comma-separated (default sfftac,ct-pid)")
    p.add_argument("--gains", metavar="FILE.json[,FILE.json]", help="parameters of the controllers the files "
                   "name, comma-separated (default: every controller's defaults)")
    p.add_argument("--n", type=positive_int, default=64, help="initial states (default 64)")
    p.add_argument("--t1", type=horizon, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--rate", type=int_type(1, 100_000), default=1000, help="sample rate [Hz] (default 1000)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the initial states (default 0)")
    p.add_argument("--variants", default=None, help="comma-separated labels of VARIANTS to run (default: all)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.json",
                   help="where the numbers go (default benchmarks/results/sim_to_sim_ROBOT.json)")
    args = p.parse_args(argv)
    out = check_out(args.out or RESULTS_DIR / f"sim_to_sim_{args.robot}.json")
    robot = get_robot(args.robot)
    params = {c: None for c in args.controllers}
    for path in [] if args.gains is None else args.gains.split(","):
        name, given = load_params(path)
        if name not in params:
            raise UsageError(f"--gains {path!r} holds {name} parameters, not one of {', '.join(params)}'s")
        params[name] = given
    variants = VARIANTS
    if args.variants is not None:
        labels = [v.strip() for v in args.variants.split(",")]
        unknown = [v for v in labels if v not in {k.strip() for k in VARIANTS}]
        if unknown:
            raise UsageError(f"--variants: unknown {unknown}; choose from {[k.strip() for k in VARIANTS]}")
        variants = {k: v for k, v in VARIANTS.items() if k.strip() in labels}
    digital = DigitalLoop(rate=args.rate)
    try:  # every plant built (and its timestep checked) before the first rollout
        arms = {k: robot.true_arm if s is None else mujoco_arm(robot, s, digital.tick) for k, s in variants.items()}
    except MuJoCoError as e:
        raise UsageError(str(e)) from None
    x0s = robot.sample_states(jax.random.PRNGKey(args.seed), args.n)
    rows = []
    for controller in args.controllers:
        for label, arm in arms.items():
            loop = robot.with_true_arm(arm).closed_loop(controller, params[controller])
            start = time.perf_counter()
            mc = run_rollouts(loop, x0s, args.t1, plants=batch_of(arm, args.n), digital=digital, progress=False)
            m = mc.metrics
            settle = np.asarray(m["settle_time"], np.float64)
            rows.append({
                "controller": controller, "plant": label, "settings": None if variants[label] is None
                else dataclasses.asdict(variants[label]), "mean_ise": float(np.mean(m["ise"])),
                "settle_p50": percentile_inf(settle, 50.0), "settle_p95": percentile_inf(settle, 95.0),
                "unsettled": int(np.sum(~np.isfinite(settle))), "failed": int(np.sum(~np.asarray(m["success"]))),
                "steady_state_error": float(np.mean(m["steady_state_error"])),
                "torque_variation": float(np.mean(m["torque_variation"])), "compile_s": mc.compile_s,
                "run_s": mc.run_s, "wall_s": time.perf_counter() - start,
            })
            print(table(rows[-1:], COLUMNS), flush=True)
    print(table(rows, COLUMNS))
    config = {"robot": args.robot, "controllers": list(args.controllers), "gains": args.gains, "n": args.n,
              "t1": args.t1, "rate_hz": args.rate, "seed": args.seed, "noise": None, "plants": "nominal",
              "mujoco": arms["MuJoCo"].describe() if "MuJoCo" in arms else None}
    save(out, "sim_to_sim", config, rows)
    return 0


main = script(main)

if __name__ == "__main__":
    raise SystemExit(main())
