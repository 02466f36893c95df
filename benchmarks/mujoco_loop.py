"""The MuJoCo closed loop's speed: MJX vmapped against the loop a user would write with MuJoCo's C library.

    python -m benchmarks.mujoco_loop [--robot panda] [--n 256] [--t1 10] [--rate 1000] [--processes 2]
                                     [--seed 0] [--out FILE.json]

Both run computed-torque PID (its default gains, the robot's torque limits, anti-windup) as a digital
controller at --rate on the arm's MuJoCo plant (as shipped: armature, damping, friction loss, limits,
implicitfast at 1 ms), the paper's disturbance as a generalised force, from the same --n initial states:

- the project: `montecarlo.run_rollouts` on the MJX plant, every core (compile and run timed apart);
- the peer: one process per core (--processes), each a Python loop over its states of `mujoco.mj_step` on the
  same plant.xml, with the law in NumPy and the nominal model from MuJoCo itself (`mj_forward` on the
  controller's model: every link 0.8, the armature exact; `mj_fullM`, `qfrc_bias`); timed as its slowest process's
  loop (its start and imports left out; the pool's wall time is kept too).

Reported: each side's seconds and rollouts per second, the ratio, the compile, and how far the two agree (the
largest difference of the tracking error max_i |z1_i| on the 0.01 s grid, and the settling times at 0.01 rad).
Writes the table and benchmarks/results/mujoco_loop_ROBOT.json.
"""

import dataclasses
import multiprocessing as mp
import time
from pathlib import Path

from sfftac_jax.devices import prefer_mjx_compiles

prefer_mjx_compiles(["--plant", "mujoco"])  # before JAX starts (benchmarks.common starts it on every core)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import int_type  # noqa: E402
from sfftac_jax.digital import DigitalLoop  # noqa: E402
from sfftac_jax.metrics import TOL, settling_time, tracking_error  # noqa: E402
from sfftac_jax.montecarlo import run_rollouts  # noqa: E402
from sfftac_jax.mujoco_plant import MuJoCoSettings, modules, mujoco_arm  # noqa: E402
from sfftac_jax.robots import get_robot  # noqa: E402
from sfftac_jax.robots.description import mjcf  # noqa: E402
from sfftac_jax.simulate import SAVE_DT, save_grid  # noqa: E402
from sfftac_jax.uncertainty import batch_of  # noqa: E402

from .common import RESULTS_DIR, check_out, horizon, positive_int, save, script, script_parser, seed_int, table  # noqa: E402, I001

CONTROLLER = "ct-pid"


@dataclasses.dataclass(frozen=True)
class Peer:
    """Everything one peer process needs (plain numbers and XML text, so that it pickles)."""

    plant_xml: str
    nominal_xml: str
    kp: float
    kd: float
    ki: float
    kaw: float
    u_max: np.ndarray
    q_start: np.ndarray
    q_final: np.ndarray
    hf: np.ndarray
    lf: np.ndarray
    omega: np.ndarray
    phase: np.ndarray
    rate: int
    t1: float


def peer_rollouts(peer: Peer, x0s: np.ndarray) -> np.ndarray:
    """The peer's loop over its states: q on the 0.01 s grid, (len(x0s), N, n)."""
    mujoco, _ = modules()
    m, nom = mujoco.MjModel.from_xml_string(peer.plant_xml), mujoco.MjModel.from_xml_string(peer.nominal_xml)
    d, dn = mujoco.MjData(m), mujoco.MjData(nom)
    n = m.nv
    ts = 1.0 / peer.rate
    steps = round(ts / m.opt.timestep)
    samples = round(peer.t1 * peer.rate)
    per_save = round(SAVE_DT * peer.rate)
    M0 = np.zeros((n, n))
    step = peer.q_start - peer.q_final
    out = np.empty((len(x0s), samples // per_save + 1, n))
    for r, x0 in enumerate(x0s):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = x0[:n], x0[n:]
        s = np.zeros(n)
        out[r, 0] = d.qpos
        for k in range(samples):
            t = k * ts
            q, qd = d.qpos.copy(), d.qvel.copy()
            e1, e4 = np.exp(-t), np.exp(-4.0 * t)
            q_d = peer.q_final + step * (4.0 / 3.0 * e1 - 1.0 / 3.0 * e4)
            qd_d = step * (-4.0 / 3.0 * e1 + 4.0 / 3.0 * e4)
            qdd_d = step * (4.0 / 3.0 * e1 - 16.0 / 3.0 * e4)
            dn.qpos[:], dn.qvel[:] = q, qd
            mujoco.mj_forward(nom, dn)
            mujoco.mj_fullM(nom, dn, M0)
            e, ed = q - q_d, qd - qd_d
            v = M0 @ (qdd_d - peer.kp * e - peer.kd * ed - peer.ki * s) + dn.qfrc_bias
            u = np.clip(v, -peer.u_max, peer.u_max)
            s = s + ts * (e - (peer.kaw / peer.ki) * np.linalg.solve(M0, u - v))
            d.ctrl[:] = u
            for i in range(steps):
                tt = t + i * m.opt.timestep
                d.qfrc_applied[:] = (peer.hf * np.sin(200.0 * np.pi * tt)
                                     + peer.lf * np.sin(peer.omega * tt + peer.phase))
                mujoco.mj_step(m, d)
            if (k + 1) % per_save == 0:
                out[r, (k + 1) // per_save] = d.qpos
    return out


def _peer_job(job):
    """(q on the grid, seconds of the loop itself: without the process's start and imports)."""
    start = time.perf_counter()
    qs = peer_rollouts(*job)
    return qs, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    p = script_parser("mujoco_loop", __doc__)
    p.add_argument("--robot", default="panda", choices=("panda", "ur5e"), help="the arm (default panda)")
    p.add_argument("--n", type=positive_int, default=256, help="initial states (default 256)")
    p.add_argument("--t1", type=horizon, default=10.0, help="horizon [s] (default 10)")
    p.add_argument("--rate", type=int_type(100, 10_000), default=1000, help="sample rate [Hz], a multiple of 100 "
                   "(default 1000)")
    p.add_argument("--processes", type=int_type(1, 256), default=2, help="peer processes (default 2, the cores)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the initial states (default 0)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.json",
                   help="where the numbers go (default benchmarks/results/mujoco_loop_ROBOT.json)")
    args = p.parse_args(argv)
    if args.rate % 100:
        p.error(f"--rate {args.rate}: a multiple of 100 Hz (the saved grid is 0.01 s)")
    out = check_out(args.out or RESULTS_DIR / f"mujoco_loop_{args.robot}.json")
    robot = get_robot(args.robot)
    digital = DigitalLoop(rate=args.rate)
    arm = mujoco_arm(robot, MuJoCoSettings(), digital.tick)
    loop = robot.with_true_arm(arm).closed_loop(CONTROLLER)
    x0s = robot.sample_states(jax.random.PRNGKey(args.seed), args.n)
    t = save_grid(args.t1, SAVE_DT)

    mc = run_rollouts(loop, x0s, args.t1, plants=batch_of(arm, args.n), digital=digital, progress=False)
    settle_mjx = np.asarray(mc.metrics["settle_time"], np.float64)

    params = loop.controller.params
    dist = loop.disturbance
    peer = Peer(
        plant_xml=arm.compiled.xml,
        nominal_xml=mjcf(robot.name, robot.mujoco_links, "the controller's model", link_scale=np.full(robot.n, 0.8),
                         damping=False, frictionloss=False, limits=False),
        kp=float(params.kp), kd=float(params.kd), ki=float(params.ki), kaw=float(params.kaw),
        u_max=np.asarray(loop.controller.u_max, np.float64), q_start=np.asarray(robot.reference.q_start, np.float64),
        q_final=np.asarray(robot.reference.q_final, np.float64), hf=np.asarray(dist.hf * dist.scale, np.float64),
        lf=np.asarray(dist.lf * dist.scale, np.float64), omega=np.asarray(dist.omega, np.float64),
        phase=np.asarray(dist.phase, np.float64), rate=args.rate, t1=args.t1,
    )
    chunks = np.array_split(np.asarray(x0s), args.processes)
    start = time.perf_counter()
    with mp.get_context("spawn").Pool(args.processes) as pool:
        results = pool.map(_peer_job, [(peer, c) for c in chunks])
    peer_wall_s = time.perf_counter() - start
    qs = np.concatenate([r[0] for r in results])
    peer_s = max(r[1] for r in results)  # the slowest process's loop, its start and imports left out
    q_ref = np.asarray(jax.vmap(lambda tt: robot.reference(tt)[0])(t))
    err_peer = np.stack([np.asarray(tracking_error(q - q_ref)) for q in qs])
    settle_peer = np.array([float(settling_time(t, e, TOL)) for e in err_peer])
    err_gap = float(np.max(np.abs(err_peer - np.asarray(mc.metrics["err"]))))
    both = np.isfinite(settle_mjx) & np.isfinite(settle_peer)
    same = np.sum((settle_peer == settle_mjx) | (~np.isfinite(settle_peer) & ~np.isfinite(settle_mjx)))
    rows = [
        {"side": "MJX, vmapped (the project)", "run_s": mc.run_s, "compile_s": mc.compile_s,
         "rollouts_per_s": args.n / mc.run_s},
        {"side": f"MuJoCo C + NumPy, {args.processes} processes", "run_s": peer_s, "compile_s": None,
         "rollouts_per_s": args.n / peer_s, "wall_s": peer_wall_s},
    ]
    ratio = peer_s / mc.run_s
    print(table(rows, [("side", "side", ""), ("run_s", "run [s]", ".1f"), ("compile_s", "compile [s]", ".1f"),
                       ("rollouts_per_s", "rollouts/s", ".2f")]))
    print(f"the project's rollouts {ratio:.2f}x the peer's speed ({(peer_s / (mc.run_s + mc.compile_s)):.2f}x "
          f"with its compile); settling times equal in {same} of {args.n}; tracking errors within {err_gap:.2g} rad")
    config = {"robot": args.robot, "controller": CONTROLLER, "n": args.n, "t1": args.t1, "rate_hz": args.rate,
              "processes": args.processes, "seed": args.seed, "plant": arm.describe()}
    save(out, "mujoco_loop", config, rows, speed_ratio=ratio,
         speed_ratio_with_compile=peer_s / (mc.run_s + mc.compile_s), settle_equal=int(same),
         tracking_error_max_abs_difference=err_gap,
         settle_p50={"mjx": float(np.median(settle_mjx)), "peer": float(np.median(settle_peer))},
         settle_max_abs_difference=float(np.max(np.abs(settle_mjx[both] - settle_peer[both]), initial=0.0)))
    return 0


main = script(main)

if __name__ == "__main__":
    raise SystemExit(main())
