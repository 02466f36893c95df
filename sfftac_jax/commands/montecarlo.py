"""`montecarlo`: settling time, ISE and error envelopes over many initial states (docs/montecarlo.md)."""

import argparse
import math
import os
import sys
import threading

import jax
import numpy as np

from ..bounds import DEFAULT_ZETA, bounds_summary
from ..cli import (
    UsageError,
    add_digital_arguments,
    add_plant_arguments,
    add_plant_engine_arguments,
    add_robot_argument,
    controller_list,
    digital_loop,
    digital_summary,
    finite_float,
    gains_for,
    host_port,
    int_type,
    plant_summary,
    positive_float,
    positive_int,
    resolve_robot,
    seed_int,
    true_plant,
    zeta_type,
)
from ..controllers import controller_names, get_controller
from ..gains import gains_to_dict
from ..initial_states import QD_RANGE, STATE_MAX, sample_initial_states
from ..io import InputError, load_npy, output_set, prepare_out_dir, save_figure, write_json, write_npz
from ..metrics import TOL
from ..montecarlo import (
    DEFAULT_CHUNK,
    ENGINES,
    ENVELOPE_PERCENTILES,
    QUEUE_LANES_CPU,
    batch_statistics,
    check_batch_fits,
    error_envelope,
    initial_error_norm,
    run_rollouts,
)
from ..parameters import to_dict
from ..plots import controller_color
from ..simulate import SAVE_DT, save_grid
from ..uncertainty import PlantSpread, plants_to_arrays, sample_plants
from .simulate import SOLVERS, check_horizon

NPZ_FIELDS = ("settle_time", "ise", "final_error", "max_abs_u", "steady_state_error", "success", "t_reached")
"""Per-rollout metrics stored in montecarlo.npz, each as `<controller>_<field>`."""
PLANT_KEY = 1
"""The true plants are drawn with key fold_in(PRNGKey(--seed), PLANT_KEY)."""
COORDINATOR_TIMEOUT_S = 60.0
"""Default --coordinator-timeout [s]: how long a process waits for the coordinator and the other processes
(jax.distributed's own default is 300 s)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "montecarlo",
        help="settling time over many initial states: montecarlo.npz, summary.json, figures",
        description=(
            "Roll out SFFTAC and/or NSFTSMC from many initial states, sharded over every device "
            "(every CPU core). Initial states: q(0) uniform in --q-range^n, qd(0) uniform in "
            "--qd-range^n (default two-link [-pi, pi]^2 x [-1, 1]^2; other robots each joint's range, docs/robots.md), "
            "or the rows [q_1..q_n, qd_1..qd_n] of --ics; theta_hat(0) = eta(0) = 0. Writes DIR/montecarlo.npz, "
            "DIR/summary.json and DIR/settle_vs_z1.png, DIR/settle_hist.png, DIR/err_envelope.png, DIR/joints.png "
            "(docs/montecarlo.md)."
        ),
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--n", type=positive_int, default=None, help="number of sampled initial states (default 4096)")
    src.add_argument("--ics", metavar="FILE.npy",
                     help="initial states: an (N, 2n) array of rows [q_1..q_n, qd_1..qd_n]")
    add_robot_argument(p)
    p.add_argument("--controller", type=controller_list, default=("sfftac", "nsftsmc"), metavar="NAME[,NAME...]",
                   help=f"controllers to run: {', '.join(controller_names())}, a comma-separated list, 'all', or "
                        "'both' (sfftac,nsftsmc; the default)")
    p.add_argument("--gains", metavar="FILE.json",
                   help="gains JSON (docs/metrics.md): SFFTAC's (their u_max is every controller's), or one naming "
                        "its controller; default: every controller's defaults (SFFTAC, NSFTSMC: the paper's)")
    p.add_argument("--seed", type=seed_int, default=0, help="PRNG seed of the sampled initial states (default 0)")
    p.add_argument("--t1", type=positive_float, default=10.0, help="horizon [s], a multiple of 0.01 (default 10)")
    p.add_argument("--tol", type=positive_float, default=TOL, help="settling band on max_i |z1_i| [rad] (default 0.01)")
    p.add_argument("--q-range", nargs=2, type=finite_float, default=None, metavar=("LO", "HI"),
                   help="range of every q_i(0) [rad] (default two-link -pi pi; other robots each joint's own range)")
    p.add_argument("--qd-range", nargs=2, type=finite_float, default=QD_RANGE, metavar=("LO", "HI"),
                   help="range of each qd_i(0) [rad/s] (default -1 1)")
    p.add_argument("--no-saturation", action="store_true", help="apply v unclipped (and drop the auxiliary system)")
    p.add_argument("--no-disturbance", action="store_true", help="switch the paper's d(t) off")
    p.add_argument("--solver", choices=("auto", *sorted(SOLVERS)), default="auto",
                   help="auto (default): stiff where it was validated to give accurate's statistics and runs faster "
                        "(SFFTAC on the two-link arm with the paper gains, nominal plant, saturation and disturbance "
                        "on, t1 <= 10 s, --tol >= 0.01), accurate elsewhere (any --gains file included); accurate: "
                        "adaptive Tsit5 rtol 1e-9, the reference (docs/montecarlo.md); stiff: Rodas5P rtol 1e-7 "
                        "with a damped I step-size control, validated with saturation and disturbance on "
                        "(benchmarks/results/validate_tier_damped_i_{seed1,seed2,4096,tuned}.json); "
                        "fast: RK4 dt=2e-4")
    p.add_argument("--chunk", type=positive_int, default=DEFAULT_CHUNK,
                   help=f"rollouts per compiled call (default {DEFAULT_CHUNK}), made a multiple of the devices")
    p.add_argument("--engine", choices=ENGINES, default="queue",
                   help="queue: lanes refilled as rollouts end (default); map: lax.map of diffrax's solve")
    p.add_argument("--lanes", type=positive_int, default=None,
                   help=f"rollouts vmapped together on one device (default on CPU: a quarter of the device's block, "
                        f"at most {QUEUE_LANES_CPU}, for the queue, 1 for map; the whole block on GPU)")
    p.add_argument("--zeta", type=zeta_type, default=DEFAULT_ZETA, help="zeta of eq. (53)-(54) for T_max (default 0.5)")
    add_plant_arguments(p)
    add_digital_arguments(p)
    add_plant_engine_arguments(p)
    p.add_argument("--coordinator", type=host_port, metavar="HOST:PORT",
                   help="jax.distributed coordinator: run as one of --num-processes processes (all get the same flags)")
    p.add_argument("--num-processes", type=positive_int, help="with --coordinator: number of processes")
    p.add_argument("--process-id", type=int_type(0, 2**31 - 1, "in [0, 2^31)"),
                   help="with --coordinator: this process's id, 0..num-processes-1")
    p.add_argument("--coordinator-timeout", type=positive_float, default=COORDINATOR_TIMEOUT_S, metavar="S",
                   help="with --coordinator: give up with an error if the job has not started (coordinator reached, "
                        f"every process joined) within S seconds (default {COORDINATOR_TIMEOUT_S:g})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.set_defaults(run=run)


def torque_variation_statistics(tv: np.ndarray) -> dict:
    """The digital loop's chattering over the batch: mean and p95 of sum_k |u_k - u_(k-1)|_1 / t1 [N m / s]."""
    tv = np.asarray(tv, np.float64)
    ok = np.isfinite(tv)
    return {"torque_variation_mean": float(np.mean(tv[ok])) if ok.any() else None,
            "torque_variation_p95": float(np.percentile(tv[ok], 95.0)) if ok.any() else None}


def check_range(name: str, lo_hi) -> tuple[float, float]:
    lo, hi = (float(v) for v in lo_hi)
    if lo > hi:
        raise UsageError(f"{name}: the low end {lo:g} exceeds the high end {hi:g}")
    if max(abs(lo), abs(hi)) > STATE_MAX:
        raise UsageError(f"{name}: {lo:g} {hi:g} leaves [-{STATE_MAX:g}, {STATE_MAX:g}], the initial states accepted")
    return lo, hi


def load_ics(path: str, n_joints: int = 2) -> np.ndarray:
    """An (N, 2n) array of finite real initial states [q_1..q_n, qd_1..qd_n], N >= 1, as float64."""
    try:  # a regular file, its header checked before anything is allocated (sfftac_jax.io)
        x = load_npy(path, "--ics:")
    except InputError as e:
        raise UsageError(str(e)) from None
    if x.ndim != 2 or x.shape[1] != 2 * n_joints:
        raise UsageError(f"--ics: {path!r} has shape {x.shape}; expected (N, {2 * n_joints}) rows "
                         f"[q_1..q_{n_joints}, qd_1..qd_{n_joints}] for a {n_joints}-joint arm")
    if x.shape[0] == 0:
        raise UsageError(f"--ics: {path!r} is empty (shape {x.shape})")
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise UsageError(f"--ics: {path!r} has dtype {x.dtype}; expected real numbers")
    x = x.astype(np.float64)
    bad = np.flatnonzero(~np.all(np.isfinite(x), axis=1))
    if bad.size:
        raise UsageError(f"--ics: {path!r} holds NaN or inf ({bad.size} row(s), first row {bad[0]})")
    bad = np.flatnonzero(np.any(np.abs(x) > STATE_MAX, axis=1))
    if bad.size:
        raise UsageError(f"--ics: {path!r} has |q| or |qd| above {STATE_MAX:g} (rad, rad/s) in {bad.size} row(s), "
                         f"first row {bad[0]}")
    return x


def stiff_validated_loop(args) -> bool:
    """Saturation and disturbance on: the loop on which benchmarks.validate_tier ran the stiff tier."""
    return not (args.no_saturation or args.no_disturbance)


def check_solver_covered(args) -> None:
    """The stiff tier reproduces ACCURATE's statistics only where its validation ran (benchmarks.validate_tier)."""
    if args.solver == "stiff" and not stiff_validated_loop(args):
        raise UsageError("--solver stiff is validated only with saturation and disturbance on "
                         "(python -m benchmarks.validate_tier); use --solver accurate")


AUTO_T1 = 10.0
"""The longest horizon [s] at which --solver auto picks the stiff tier: the validation's (benchmarks.validate_tier)."""


def solver_for(args, robot, name: str, spread: PlantSpread) -> str:
    """The tier of `name`'s rollouts: --solver, or for auto the stiff tier where it reproduced ACCURATE's
    Monte-Carlo statistics and ran faster (a controller of robot.stiff_controllers at its default parameters,
    the nominal plant, saturation and disturbance on, t1 and the settling band within the validation's),
    ACCURATE elsewhere. Gains from a file are never assumed validated: stiffer gains move the boundary layer
    that STIFF's tolerance was chosen for, so they run on the reference unless --solver stiff is asked for."""
    if args.solver != "auto":
        return args.solver
    validated = (name in robot.stiff_controllers and args.gains is None and spread.is_nominal
                 and stiff_validated_loop(args) and args.t1 <= AUTO_T1 and args.tol >= TOL)
    return "stiff" if validated else "accurate"


def check_distributed(args) -> None:
    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if any(given) and not all(given):
        raise UsageError("--coordinator, --num-processes and --process-id go together")
    if args.coordinator is not None and not 0 <= args.process_id < args.num_processes:
        raise UsageError(f"--process-id must lie in 0..{args.num_processes - 1}, got {args.process_id}")


def start_distributed(args) -> None:
    """Join the jax.distributed job; must run before JAX touches a device."""
    # CPU processes exchange results (the final gather) through gloo; GPUs use their own runtime.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    timeout = args.coordinator_timeout

    def give_up():
        # At its deadline jax.distributed aborts the whole process (SIGABRT, a C++ stack trace), which no
        # except clause can catch: end it first, with one line and exit code 2. Nothing is written yet.
        print(f"error: --coordinator {args.coordinator}: the jax.distributed job did not start within {timeout:g} s "
              f"(coordinator unreachable, or not all {args.num_processes} processes joined; see "
              "--coordinator-timeout)", file=sys.stderr, flush=True)
        os._exit(2)

    timer = threading.Timer(timeout, give_up)
    timer.daemon = True
    timer.start()
    try:
        jax.distributed.initialize(
            coordinator_address=args.coordinator, num_processes=args.num_processes, process_id=args.process_id,
            initialization_timeout=math.ceil(timeout) + 30,  # a backstop: the timer ends the process first
        )
    finally:
        timer.cancel()


def run(args: argparse.Namespace) -> int:
    gains, params = gains_for(args.gains, args.controller)
    check_horizon(args.t1)
    robot = resolve_robot(args)
    if args.q_range is not None:
        q_range = check_range("--q-range", args.q_range)
    else:
        q_range = robot.sample_q_range  # two-link: the scalars (-pi, pi); else (n,) lows and highs
    qd_range = check_range("--qd-range", args.qd_range)
    check_distributed(args)
    check_solver_covered(args)
    digital = digital_loop(args)
    robot = true_plant(args, robot, digital)
    ics = load_ics(args.ics, robot.n) if args.ics is not None else None
    try:  # before the states are drawn: 10^12 of them would end in an XLA abort
        check_batch_fits(len(ics) if ics is not None else 4096 if args.n is None else args.n, args.t1, args.chunk)
    except ValueError as e:
        raise UsageError(f"{'--ics' if ics is not None else '--n'}: {e}") from None
    if args.coordinator is not None:
        start_distributed(args)
    writer = jax.process_index() == 0
    out = prepare_out_dir(args.out) if writer else None

    if ics is None:
        n = 4096 if args.n is None else args.n
        x0s = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), n, robot.n, q_range, qd_range))
        q_range_json = [np.asarray(v, np.float64).tolist() for v in q_range]
        source = {"source": "uniform", "seed": args.seed, "q_range": q_range_json, "qd_range": list(qd_range)}
    else:
        x0s = ics
        source = {"source": "file", "file": args.ics, "q_range": None, "qd_range": None}
    q_d0 = np.asarray(robot.reference(0.0)[0])
    norm = initial_error_norm(x0s, q_d0)
    controllers = args.controller
    spread = PlantSpread(args.plant_spread, args.payload)
    # The plants' key is folded off the states' seed, so that --ics runs and sampled runs draw alike.
    plants = sample_plants(
        jax.random.fold_in(jax.random.PRNGKey(args.seed), PLANT_KEY), len(x0s), spread, robot.true_arm
    )
    first = robot.closed_loop(controllers[0], params[controllers[0]])  # every controller shares its limit
    u_max = np.broadcast_to(np.asarray(first.controller.u_max, np.float64), (robot.n,))

    arrays = {"x0": x0s, "t": save_grid(args.t1, SAVE_DT), "z1_0_norm": norm,
              "envelope_percentiles": np.array(ENVELOPE_PERCENTILES), **plants_to_arrays(plants)}
    per_controller, devices, parameters = {}, None, {}
    for name in controllers:
        loop = robot.closed_loop(name, params[name], disturbance=not args.no_disturbance,
                                 saturation=not args.no_saturation)
        tier = solver_for(args, robot, name, spread)
        mc = run_rollouts(
            loop, x0s, args.t1, plants=plants, solver=SOLVERS[tier], tol=args.tol, chunk=args.chunk,
            lanes=args.lanes, engine=args.engine, progress=not args.no_progress, desc=name, digital=digital,
            noise_seed=args.noise_seed,
        )
        m = mc.metrics
        parameters[name] = to_dict(loop.controller.params)
        devices = {"devices": mc.devices, "n_devices": len(mc.devices), "process_count": jax.process_count(),
                   "engine": mc.engine, "chunk": mc.chunk, "lanes": mc.lanes}
        for key in NPZ_FIELDS + (("torque_variation",) if digital is not None else ()):
            arrays[f"{name}_{key}"] = m[key]
        arrays[f"{name}_err_envelope"] = error_envelope(m["err"])
        stats = batch_statistics(m, x0s, norm, u_max)
        stats["n_in_envelope"] = int(np.sum(np.all(np.isfinite(m["err"]), axis=1)))
        if digital is not None:
            stats.update(torque_variation_statistics(m["torque_variation"]))
        stats["solver"] = tier if digital is None else "digital"
        stats["timing"] = {"compile_s": mc.compile_s, "run_s": mc.run_s, "rollouts_per_s": mc.rollouts_per_s}
        per_controller[name] = stats
        if stats["failed"]["count"] and writer:
            print(f"warning: {name}: {stats['failed']['count']} rollout(s) failed; listed in summary.json",
                  file=sys.stderr)

    summary = {
        "robot": robot.describe(),
        "n": int(x0s.shape[0]),
        "controllers": list(controllers),
        "initial_states": source,
        "q_range": source["q_range"],
        "qd_range": source["qd_range"],
        "x0_min": x0s.min(axis=0),
        "x0_max": x0s.max(axis=0),
        "q_d0": q_d0,
        "z1_0_norm_min": float(norm.min()),
        "z1_0_norm_max": float(norm.max()),
        "t1": args.t1,
        "tol": args.tol,
        "saturation": not args.no_saturation,
        "disturbance": not args.no_disturbance,
        "solver": args.solver if digital is None else "digital",
        "plant": plant_summary(robot),
        "digital": None if digital is None else {**digital_summary(digital, robot), "noise_seed": args.noise_seed,
                                                 "noise_key": "fold_in(PRNGKey(noise_seed), row)"},
        "plants": {**spread.describe(robot.true_arm), "seed": args.seed, "key": f"fold_in(PRNGKey(seed), {PLANT_KEY})"},
        "gains": gains_to_dict(gains),
        "bounds": bounds_summary(gains, args.zeta, robot.n),
        "parameters": parameters,
        "execution": devices,
        **per_controller,
    }
    if writer:
        with output_set(out) as stage:  # the six files appear together or not at all
            write_npz(stage / "montecarlo.npz", **arrays)
            write_json(stage / "summary.json", summary)
            write_figures(stage, arrays, summary, u_max)
        print(f"wrote {out / 'montecarlo.npz'}, {out / 'summary.json'} and 4 figures")
    if args.coordinator is not None:
        jax.distributed.shutdown()
    return 0


def label(name: str) -> str:
    return get_controller(name).label


def write_figures(out, arrays: dict, summary: dict, u_max: np.ndarray) -> None:
    """settle_vs_z1.png, settle_hist.png, err_envelope.png (one panel or colour per controller) and
    joints.png (every joint)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    controllers, b, t1 = summary["controllers"], summary["bounds"], summary["t1"]
    tag = f"N = {summary['n']}, {'with' if summary['saturation'] else 'without'} saturation"
    norm = arrays["z1_0_norm"]

    fig, axes = plt.subplots(1, len(controllers), figsize=(5.5 * len(controllers), 4.2), squeeze=False, sharey=True)
    for ax, name in zip(axes[0], controllers, strict=True):
        st = arrays[f"{name}_settle_time"]
        ok = np.isfinite(st)
        failed = ~arrays[f"{name}_success"]
        unsettled = ~ok & ~failed
        ax.scatter(norm[ok], st[ok], s=4, alpha=0.4, color=controller_color(name), label="settled")
        if unsettled.any():
            ax.scatter(norm[unsettled], np.full(unsettled.sum(), t1), s=12, marker="x", color="red",
                       label=f"not settled by t1 ({unsettled.sum()})")
        if failed.any():
            ax.scatter(norm[failed], np.full(failed.sum(), t1), s=12, marker="v", color="black",
                       label=f"solve failed, at t1 ({failed.sum()})")
        ax.axhline(b["T_max"], color="k", lw=1, label=f"T_max eq. (54), zeta = {b['zeta']:g}: {b['T_max']:.2f} s")
        ax.axhline(b["T_max_zeta_to_1"], color="k", lw=1, ls="-.",
                   label=f"T_max as zeta -> 1: {b['T_max_zeta_to_1']:.2f} s")
        ax.axhline(b["T_star_zeta_to_1"], color="k", lw=1, ls="--",
                   label=f"least bound T* as zeta -> 1: {b['T_star_zeta_to_1']:.2f} s")
        ax.set_xlabel("||z1(0)|| [rad]")
        ax.set_title(f"{label(name)}, tol {summary['tol']:g} rad")
        ax.legend(fontsize=7, loc="upper left")
    axes[0, 0].set_ylabel("settling time [s]")
    fig.suptitle(f"Settling time against initial error ({tag})", fontsize=10)
    fig.tight_layout()
    save_figure(fig, out / "settle_vs_z1.png")

    fig, ax = plt.subplots(figsize=(6, 4))
    finite = [arrays[f"{c}_settle_time"][np.isfinite(arrays[f"{c}_settle_time"])] for c in controllers]
    values = np.concatenate(finite)
    bins = np.arange(math.floor(values.min() * 10) / 10, values.max() + 0.2, 0.05) if values.size else 10
    for name, st in zip(controllers, finite, strict=True):
        ax.hist(st, bins=bins, alpha=0.6, color=controller_color(name),
                label=f"{label(name)} ({summary['n'] - st.size} not settled)")
    ax.axvline(b["T_max"], color="k", lw=1, label=f"T_max (zeta = {b['zeta']:g})")
    ax.set_xlabel("settling time [s]")
    ax.set_ylabel("initial states")
    ax.set_title(f"Settling time at {summary['tol']:g} rad ({tag})", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, out / "settle_hist.png")

    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    t = arrays["t"]
    floor = 1e-12  # err can be exactly 0 at t = 0 for a state on the reference; keep the log axis finite
    for name in controllers:
        p5, p50, p95, p100 = np.maximum(arrays[f"{name}_err_envelope"], floor)
        ax.fill_between(t, p5, p95, color=controller_color(name), alpha=0.25, label=f"{label(name)} 5-95 %")
        ax.plot(t, p50, color=controller_color(name), lw=1.2, label=f"{label(name)} median")
        ax.plot(t, p100, color=controller_color(name), lw=0.8, ls=":", label=f"{label(name)} max")
    ax.axhline(summary["tol"], color="k", lw=0.8, ls="--", label=f"tol {summary['tol']:g} rad")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("max_i |z1_i(t)| [rad]")
    ax.set_title(f"Tracking-error envelope over initial states ({tag})", fontsize=10)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    save_figure(fig, out / "err_envelope.png")

    write_joint_figure(out, arrays, summary, u_max)


def write_joint_figure(out, arrays: dict, summary: dict, u_max: np.ndarray) -> None:
    """joints.png: per joint, the spread over initial states of |z1_i(t1)| and of max_t |u_i| / u_max_i."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    controllers = summary["controllers"]
    n = len(u_max)
    joints = np.arange(1, n + 1)
    width = 0.8 / len(controllers)
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 1.2 * n + 3), 6.5), sharex=True)
    for j, name in enumerate(controllers):
        ok = arrays[f"{name}_success"]
        pos = joints - 0.4 + width * (j + 0.5)
        final = np.maximum(np.abs(arrays[f"{name}_final_error"][ok]), 1e-12)
        used = arrays[f"{name}_max_abs_u"][ok] / u_max
        for ax, data in ((axes[0], final), (axes[1], used)):
            if data.shape[0]:
                parts = ax.boxplot([data[:, i] for i in range(n)], positions=pos, widths=width * 0.9,
                                   patch_artist=True, showfliers=True, flierprops={"markersize": 2})
                for box in parts["boxes"]:
                    box.set_facecolor(controller_color(name))
                    box.set_alpha(0.5)
        axes[0].plot([], [], color=controller_color(name), lw=6, alpha=0.5, label=label(name))
    axes[0].axhline(summary["tol"], color="k", lw=0.8, ls="--", label=f"tol {summary['tol']:g} rad")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("|z1_i(t1)| [rad]")
    axes[0].legend(fontsize=8)
    axes[1].axhline(1.0, color="k", lw=0.8, ls=":", label="u_max_i")
    axes[1].set_ylabel("max_t |u_i| / u_max_i")
    axes[1].set_xticks(joints, [f"joint {i}\n({u:g} N m)" for i, u in zip(joints, u_max, strict=True)])
    robot = summary["robot"]["name"]
    axes[0].set_title(f"Every joint over {summary['n']} initial states ({robot}, t1 = {summary['t1']:g} s)",
                      fontsize=10)
    fig.tight_layout()
    save_figure(fig, out / "joints.png")
