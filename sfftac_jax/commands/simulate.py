"""`simulate`: one rollout, written as trajectory.npz, summary.json and trajectory.png."""

import argparse

import jax.numpy as jnp
import numpy as np

from .. import PAPER_CASES
from ..bounds import DEFAULT_ZETA, bounds_summary
from ..cli import (
    RolloutError,
    UsageError,
    add_controller_argument,
    add_digital_arguments,
    add_plant_engine_arguments,
    add_robot_argument,
    digital_loop,
    digital_summary,
    gains_for,
    plant_summary,
    positive_float,
    resolve_robot,
    true_plant,
)
from ..controllers import build_controller, get_controller
from ..digital import row_key, simulate_digital
from ..gains import SFFTACGains, load_gains
from ..io import output_set, prepare_out_dir, save_figure, write_json, write_npz, write_text
from ..metrics import TOL, summarize
from ..parameters import to_dict
from ..plots import plot_rollout
from ..simulate import SAVE_DT, SOLVERS, Trajectory, save_grid, simulate


def add_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="one rollout: trajectory.npz, summary.json and trajectory.png",
        description=(
            "Simulate one initial-state case (two-link: the paper's; other robots: docs/robots.md). Writes "
            "DIR/trajectory.npz (t (N,); q, qd, q_ref, u, v, z1, z2, eta (N, n); theta_hat (N,); every 0.01 s), "
            "DIR/summary.json (settling time at 0.01 rad, ISE, steady-state error, peak |u|; see README) and "
            "DIR/trajectory.png (every joint: q with q_d, |z1|, u / u_max). With --plant mujoco also DIR/plant.xml, "
            "the MuJoCo model it stepped, and in trajectory.npz mujoco_ctrl and mujoco_qfrc_applied (S, n), the "
            "torque and the disturbance applied at each of its S MuJoCo steps (docs/mujoco.md: a replay)."
        ),
    )
    p.add_argument("--case", type=int, choices=sorted(PAPER_CASES), required=True,
                   help="initial state: the paper's case 1 or 2 (two-link); 0.5 rad off the reference's start, "
                        "alternating in sign (other robots)")
    add_robot_argument(p)
    add_controller_argument(p)
    p.add_argument("--gains", metavar="FILE.json",
                   help="the controller's gains JSON (docs/metrics.md format); default: its defaults (SFFTAC, "
                        "NSFTSMC: the paper's); SFFTAC gains given to another controller set only its u_max")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s], a multiple of 0.01 (default 10)")
    p.add_argument("--no-disturbance", action="store_true", help="switch the paper's d(t) off")
    p.add_argument("--solver", choices=sorted(SOLVERS), default="accurate",
                   help="accurate: adaptive Tsit5 (default); stiff: Rodas5P rtol 1e-7, several times faster, "
                        "looser mid-trajectory (README, Solver); fast: RK4 dt=2e-4, quick looks only")
    add_digital_arguments(p)
    add_plant_engine_arguments(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.set_defaults(run=run)


def load_gains_arg(path: str | None) -> SFFTACGains:
    return SFFTACGains() if path is None else load_gains(path)


def check_horizon(t1: float) -> None:
    try:
        save_grid(t1, SAVE_DT)
    except ValueError as e:
        raise UsageError(f"--t1: {e}") from None


def check_success(traj: Trajectory, what: str) -> None:
    """Raise RolloutError if the solve failed or went non-finite, naming the time reached."""
    if not bool(traj.success):
        reached = float(traj.t_reached)
        raise RolloutError(
            f"{what}: the solve failed or went non-finite; values are finite only up to t = {reached:g} s"
            if np.isfinite(reached)
            else f"{what}: the solve failed or went non-finite at t = 0"
        )


def run(args: argparse.Namespace) -> int:
    cls = get_controller(args.controller)
    gains = gains_for(args.gains, (args.controller,))[1][args.controller]
    check_horizon(args.t1)
    robot = resolve_robot(args)
    # The parameters as given (lent SFFTAC gains: the controller's defaults at their u_max), before the robot's
    # own actuator limit, if it has one, replaces u_max in the loop.
    own = build_controller(args.controller, robot.nominal_arm, gains).params
    digital = digital_loop(args)
    robot = true_plant(args, robot, digital)
    out = prepare_out_dir(args.out)
    loop = robot.closed_loop(args.controller, gains, disturbance=not args.no_disturbance)
    x0 = robot.cases[args.case]
    mujoco = {}
    if digital is None:
        traj, extra = simulate(loop, jnp.array(x0), args.t1, solver=SOLVERS[args.solver]), {}
    else:  # the noise of row 0 of a Monte-Carlo with the same --noise-seed
        engine = loop.plant.integrates_itself
        traj, tv, *held = simulate_digital(loop, jnp.array(x0), args.t1, digital, row_key(args.noise_seed, 0),
                                           held_torques=engine)
        extra = {"digital": {**digital_summary(digital, robot), "noise_seed": args.noise_seed},
                 "torque_variation": float(tv)}
        if engine:
            mujoco = replay_inputs(loop, held[0])
    check_success(traj, f"{robot.name}, case {args.case}, {args.controller}")

    summary = {
        "robot": robot.describe(),
        "case": args.case,
        "x0": [float(v) for v in x0],
        "controller": args.controller,
        "t1": args.t1,
        "disturbance": not args.no_disturbance,
        "solver": args.solver if digital is None else "digital",
        "num_steps": int(traj.num_steps),
        **summarize(traj, TOL),
        **extra,
        "plant": plant_summary(robot),
        "gains": to_dict(own),
        **({"bounds": bounds_summary(own, DEFAULT_ZETA, robot.n)} if cls.certified else {}),
    }
    title = f"{robot.name}, case {args.case}, {cls.label}"
    with output_set(out) as stage:  # the files appear together or not at all
        write_npz(stage / "trajectory.npz", **{k: np.asarray(v) for k, v in traj.arrays().items()}, **mujoco)
        write_json(stage / "summary.json", summary)
        save_figure(plot_rollout(traj, loop.controller.u_max, title), stage / "trajectory.png")
        if mujoco:
            write_text(stage / "plant.xml", loop.plant.compiled.xml)
    extra_file = f", {out / 'plant.xml'}" if mujoco else ""
    print(f"wrote {out / 'trajectory.npz'}, {out / 'summary.json'}{extra_file} and {out / 'trajectory.png'}")
    return 0


def replay_inputs(loop, held) -> dict[str, np.ndarray]:
    """What MuJoCo's C library needs to replay a rollout on plant.xml (`mujoco_plant.replay`): at each MuJoCo
    step s, mujoco_ctrl[s] (the torque held over its tick) and mujoco_qfrc_applied[s] (d at the step's start)."""
    import jax

    arm = loop.plant
    held = np.asarray(held)
    ticks = held.shape[0]
    t = (np.arange(ticks)[:, None] * arm.steps + np.arange(arm.steps)[None, :]) * arm.timestep
    d = np.asarray(jax.vmap(loop.disturbance)(jnp.asarray(t.reshape(-1))))
    return {"mujoco_ctrl": np.repeat(held, arm.steps, axis=0), "mujoco_qfrc_applied": d}
