"""What an n-joint arm costs: the closed-loop vector field and a 10 s rollout, two-link against PUMA 560.

    python -m benchmarks.robots [--robots two-link,puma560] [--batch 8,32,128,512] [--rollouts 16]
                                [--repeats 3] [--out FILE.json]

Per robot: the vector field (SFFTAC and NSFTSMC, paper gains, true and nominal model) vmapped over each
--batch of states, timed over 50 chained evaluations inside one jit (us per state-evaluation), and its
parts (M, C qd + G, M and one solve with it, M and its smallest eigenvalue) at the largest batch; then
--rollouts Monte-Carlo rollouts of 10 s (`montecarlo.run_rollouts`, ACCURATE, every core) for both
controllers: compile and run seconds, rollouts per second, and the accepted steps of one rollout. For
an arm from a URDF the vector fields, M, C qd + G and the rollouts are also timed with adam's JAX
backend (suffix ", adam.jax"), the baseline of robots/casadi_jax.py.
Writes the table and benchmarks/results/robots.json.
"""

import time

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import int_type  # noqa: E402
from sfftac_jax.montecarlo import run_rollouts  # noqa: E402
from sfftac_jax.robots import get_robot  # noqa: E402
from sfftac_jax.simulate import ACCURATE, simulate  # noqa: E402

from .common import add_common_args, check_out, int_list, save, script, script_parser, table  # noqa: I001  (sets the cores first)

CHAIN = 50
"""Vector-field evaluations chained in one compiled call (so dispatch does not count)."""


def per_state_us(fn, xs, repeats: int) -> float:
    """Microseconds per state of fn (vmapped over xs), from CHAIN chained evaluations, best of `repeats`."""

    @jax.jit
    def chained(x):
        def body(i, x):
            return x + 1e-12 * jax.vmap(lambda xx: fn(i * 1e-3, xx))(x)

        return jax.lax.fori_loop(0, CHAIN, body, x)

    jax.block_until_ready(chained(xs))
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(chained(xs))
        best = min(best, time.perf_counter() - start)
    return best / CHAIN / xs.shape[0] * 1e6


def loops(robot, controller: str) -> dict:
    """{dynamics: closed loop}: the robot's own and, where the arm has one (a URDF's), the adam.jax baseline."""
    loop = robot.closed_loop(controller)
    out = {"": loop}
    if robot.true_arm.baseline_twin() is not None:
        base = eqx.tree_at(lambda lp: lp.plant, loop, loop.plant.baseline_twin())
        out[", adam.jax"] = eqx.tree_at(lambda lp: lp.controller.nominal, base, loop.controller.nominal.baseline_twin())
    return out


def vector_field_rows(name: str, batches: list[int], repeats: int) -> list[dict]:
    robot = get_robot(name)
    arm, n = robot.true_arm, robot.n
    rows = []
    for controller in ("sfftac", "nsftsmc"):
        for suffix, loop in loops(robot, controller).items():
            for b in batches:
                x = jax.vmap(loop.initial_state)(jnp.asarray(robot.sample_states(jax.random.PRNGKey(0), b)))
                rows.append({"robot": name, "part": f"vector field, {controller}{suffix}", "batch": b,
                             "us_per_state": per_state_us(loop.vector_field, x, repeats)})
    b = batches[-1]
    x = jax.vmap(robot.closed_loop("sfftac").initial_state)(jnp.asarray(robot.sample_states(jax.random.PRNGKey(0), b)))
    parts = {
        "M(q)": lambda t, xx: jnp.zeros_like(xx).at[:n].set(jnp.sum(arm.mass_matrix(xx[:n]), axis=1)),
        "C qd + G": lambda t, xx: jnp.zeros_like(xx).at[:n].set(arm.bias(xx[:n], xx[n: 2 * n])),
        "M solve": lambda t, xx: jnp.zeros_like(xx).at[:n].set(arm.solve_mass(arm.mass_matrix(xx[:n]), xx[n: 2 * n])),
        "lambda_min(M)": lambda t, xx: jnp.zeros_like(xx).at[0].set(arm.min_mass_eigenvalue(arm.mass_matrix(xx[:n]))),
    }
    adam = arm.baseline_twin()  # the same M and C qd + G by adam's JAX backend, the baseline (a URDF's arm)
    if adam is not None:
        parts["M(q), adam.jax"] = lambda t, xx: jnp.zeros_like(xx).at[:n].set(jnp.sum(adam.mass_matrix(xx[:n]), axis=1))
        parts["C qd + G, adam.jax"] = lambda t, xx: jnp.zeros_like(xx).at[:n].set(adam.bias(xx[:n], xx[n: 2 * n]))
    for part, fn in parts.items():
        rows.append({"robot": name, "part": part, "batch": b, "us_per_state": per_state_us(fn, x, repeats)})
    return rows


def rollout_rows(name: str, n_rollouts: int) -> list[dict]:
    robot = get_robot(name)
    x0s = robot.sample_states(jax.random.PRNGKey(0), n_rollouts)
    rows = []
    for controller in ("sfftac", "nsftsmc"):
        for suffix, loop in loops(robot, controller).items():
            run = run_rollouts(loop, x0s, 10.0, solver=ACCURATE, progress=False)
            one = simulate(loop, jnp.asarray(x0s[0]), 10.0)
            rows.append({"robot": name, "controller": controller + suffix, "rollouts": n_rollouts,
                         "compile_s": run.compile_s, "run_s": run.run_s, "rollouts_per_s": run.rollouts_per_s,
                         "lanes": run.lanes, "steps_state0": int(one.num_steps),
                         "settled": int(np.isfinite(run.metrics["settle_time"]).sum())})
    return rows


@script
def main(argv=None) -> int:
    p = script_parser("robots", __doc__)
    p.add_argument("--robots", default="two-link,puma560",
                   help="comma-separated robot names or URDF paths, as --robot takes them (default two-link,puma560)")
    p.add_argument("--batch", type=int_list, default=[8, 32, 128, 512], help="vmapped batch sizes")
    p.add_argument("--rollouts", type=int_type(0, 10**6), default=16,
                   help="10 s rollouts per robot and controller (0: none)")
    add_common_args(p, "robots")
    args = p.parse_args(argv)
    out = check_out(args.out)
    names = [r for r in args.robots.split(",") if r]
    for name in names:
        get_robot(name)  # a bad name stops here, before any timing
    vf = [row for name in names for row in vector_field_rows(name, args.batch, args.repeats)]
    print(table(vf, [("robot", "robot", ""), ("part", "part", ""), ("batch", "batch", "d"),
                     ("us_per_state", "us / state", ".2f")]))
    ro = [row for name in names for row in rollout_rows(name, args.rollouts)] if args.rollouts > 0 else []
    if ro:
        print(table(ro, [("robot", "robot", ""), ("controller", "controller", ""), ("compile_s", "compile s", ".1f"),
                         ("run_s", "run s", ".1f"), ("rollouts_per_s", "rollouts/s", ".3f"),
                         ("steps_state0", "steps (state 0)", "d"), ("settled", "settled", "d")]))
    save(out, "robots", {"robots": names, "batch": args.batch, "rollouts": args.rollouts, "chain": CHAIN},
         {"vector_field": vf, "rollouts": ro})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
