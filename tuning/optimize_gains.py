"""`python -m tuning.optimize_gains --out DIR`: tune SFFTAC's gains through the differentiable rollout.

Each iteration draws a batch of initial states from the Monte-Carlo default distribution (plus
the paper's two cases), each paired with a true plant drawn from --plant-spread / --payload (the
controller keeps the nominal model), takes forward-mode gradients of the mean tracking cost
through the diffrax solve (`tuning.objective`) and updates an unconstrained theta
(`tuning.params`) with Adam, or runs one CMA-ES generation or random-search round on the same batch
(`--method cmaes | random`). Every iterate keeps the fixed-time certificate T_max <= --max-t-max
(`tuning.certificate`). Every `--eval-every` iterations the iterate is scored on a held-out set
with its own seed, on the nominal plant and on held-out plants, with the ACCURATE solve over 10 s;
DIR/gains.json always holds the best gains so far on that held-out cost, with their certificate.
`--robot puma560` (or a URDF) tunes on that n-joint arm instead of the paper's (docs/robots.md).

Writes in DIR (atomically, through sfftac_jax.io): gains.json, history.csv, report.json,
tuning_cost.png, tuning_tracking.png, tuning_settling.png and checkpoint.npz. docs/tuning.md
describes the cost, the gradient hazard and how it is handled, and every file.

This module holds the command line (the parser, its checks, the configuration that --resume must
match), the training batches, gains.json and the loop; the held-out evaluation and its targets are
`tuning.evaluation`'s, history.csv, report.json, the figures and the summary `tuning.report`'s.
"""

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sfftac_jax import interrupts, io  # noqa: E402
from sfftac_jax.bounds import DEFAULT_ZETA, gains_with_certificate, t_max  # noqa: E402
from sfftac_jax.cli import (  # noqa: E402
    UsageError,
    add_controller_argument,
    add_digital_arguments,
    add_plant_arguments,
    add_robot_argument,
    count_or_zero,
    digital_loop,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
    resolve_robot,
    run_reporting_errors,
    seed_int,
    t_max_bound,
    tail_level,
    unit_fraction,
    zeta_type,
)
from sfftac_jax.controllers import get_controller, load_params  # noqa: E402
from sfftac_jax.io import prepare_out_dir, write_json, write_text  # noqa: E402
from sfftac_jax.montecarlo import check_batch_fits  # noqa: E402
from sfftac_jax.parameters import to_dict  # noqa: E402
from sfftac_jax.robots import get_robot  # noqa: E402
from sfftac_jax.simulate import SAVE_DT, save_grid  # noqa: E402
from sfftac_jax.uncertainty import PlantSpread, sample_plants  # noqa: E402

from . import checkpoint, gap, heldout  # noqa: E402
from .background import in_background  # noqa: E402
from .certificate import Certificate, NoCertificate  # noqa: E402
from .evaluation import Evaluator, optimality_gaps, robustness_checks, score_test_set  # noqa: E402
from .methods import METHODS, make_method  # noqa: E402
from .objective import CostWeights, digital_rows  # noqa: E402
from .params import VARPI2_FLOOR, Reparam, parse_freeze  # noqa: E402
from .report import HISTORY_COLUMNS, history_csv, history_row, print_summary, write_outputs  # noqa: E402

TRAIN_RATE = 1000
TRAIN_NOISE = (1e-3, 0.1)
"""The default training loop: the digital controller at 1 kHz with sensor noise of std 1e-3 rad on q and
0.1 rad/s on qd, the harder of the deployment conditions (tuning/deployment.py); chosen by measurement
(docs/tuning.md). `--rate continuous` trains on the continuous loop, without these noise defaults."""

PLANT_KEY = 1
"""Training plants of iteration k use key fold_in(fold_in(PRNGKey(seed), k), PLANT_KEY)."""

TV_CAP_WEIGHT = 20.0
"""--w-tv-cap's default: at 1.1x the cap the hinge costs 0.2, at 1.5x 5, against held-out costs of 20-40."""
TV_REFERENCE_BATCHES = 4
"""--tv-cap's training reference: the default parameters' mean tv over the digital rows of iterations 1..4."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tuning.optimize_gains",
        description=(
            "Tune SFFTAC's gains (k1..k3, lambda1..3, gamma1, gamma2, c1..c4, varpi2) by forward-mode "
            "gradients through the diffrax rollout (Adam), by CMA-ES or by random search, on batches of "
            "random initial states plus the paper's two cases, each on a true plant drawn around the "
            "paper's (robust tuning), keeping the certified fixed-time bound T_max <= --max-t-max, with "
            "best-so-far selection on a held-out set. Writes DIR/gains.json, history.csv, report.json, "
            "three figures and checkpoint.npz (docs/tuning.md)."
        ),
    )
    p.add_argument("--out", metavar="DIR", help="output folder (created if missing; with --resume: that one)")
    add_robot_argument(p)
    add_controller_argument(p, required=False, default="sfftac")
    p.add_argument("--iters", type=positive_int, default=80, help="iterations in total (default 80)")
    p.add_argument("--batch", type=positive_int, default=12,
                   help="random states per iteration, plus the 2 paper cases (default 12)")
    p.add_argument("--lr", type=positive_float, default=0.15, help="Adam step size on the log-scale theta (0.15)")
    p.add_argument("--method", choices=METHODS, default="adam", help="default adam; cmaes needs [bench]")
    p.add_argument("--sigma0", type=positive_float, default=0.3,
                   help="CMA-ES initial step / random search's spread in theta, a log scale (default 0.3)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the training batches (default 0)")
    p.add_argument("--init", metavar="FILE.json",
                   help="starting gains of --controller, docs/metrics.md format (default: its defaults; SFFTAC: the "
                        "paper's)")
    p.add_argument("--freeze", metavar="KEYS",
                   help="comma-separated gains held at their start value, e.g. k1,lambda1 (default: tune every key of "
                        "the controller's `tunable`, docs/controllers.md)")
    p.add_argument("--resume", metavar="DIR", help="continue the checkpoint in DIR (same options; --iters may grow)")
    c = p.add_argument_group("certificate (SFFTAC's T_max, eq. 54; docs/tuning.md; a controller without one has none)")
    c.add_argument("--max-t-max", type=t_max_bound, default=None, metavar="SECONDS",
                   help="every iterate keeps T_max(zeta) <= SECONDS; default: the starting gains' own T_max "
                        "(17.57 s for the paper's gains); inf: no certificate")
    c.add_argument("--zeta", type=zeta_type, default=DEFAULT_ZETA, help=f"zeta of T_max (default {DEFAULT_ZETA:g})")
    add_plant_arguments(p, spread=0.2, payload="0:0.5")
    add_digital_arguments(p, rate=TRAIN_RATE, noise_q=TRAIN_NOISE[0], noise_qd=TRAIN_NOISE[1])
    g = p.add_argument_group("cost (docs/tuning.md)")
    g.add_argument("--horizon", type=positive_float, default=4.0, help="training horizon [s], multiple of 0.01 (4)")
    g.add_argument("--w-time", type=nonnegative_float, default=0.1, help="weight of ITAE = int t err dt (0.1)")
    g.add_argument("--w-band", type=nonnegative_float, default=2.0, help="weight of the seconds outside 0.01 rad (2)")
    g.add_argument("--w-effort", type=nonnegative_float, default=0.0, help="weight of int |u/u_max|^2 dt / n (0)")
    g.add_argument("--w-chatter", type=nonnegative_float, default=0.0, help="weight of sum |du/u_max|^2 / n (0)")
    g.add_argument("--w-tv", type=nonnegative_float, default=0.006,
                   help="weight of the digital loop's torque variation, sum |du|_1 / (t1 n u_max) (0.006)")
    g.add_argument("--tv-cap", type=positive_float, default=None, metavar="RATIO",
                   help="on the digital loop: a hinge on the batch's mean torque variation above RATIO times the "
                        "controller's default parameters' (measured at the start on the first training batches, "
                        "and on each digital held-out set for the selection); default: no cap")
    g.add_argument("--w-tv-cap", type=positive_float, default=TV_CAP_WEIGHT,
                   help=f"weight of that hinge, w * max(0, tv / cap - 1)^2 ({TV_CAP_WEIGHT:g})")
    g.add_argument("--w-tail", type=nonnegative_float, default=0.5,
                   help="weight of CVaR, the mean cost of the worst --tail-level of the batch's rows (0.5)")
    g.add_argument("--tail-level", type=tail_level, default=0.25, help="the tail's fraction, in (0, 1] (0.25)")
    g.add_argument("--continuous-fraction", type=unit_fraction, default=0.0, metavar="F",
                   help="on the digital loop: this fraction of each batch's rows runs on the continuous loop with "
                        "exact measurements instead, spread evenly (default 0)")
    g.add_argument(
        "--varpi2-floor", type=positive_float, default=VARPI2_FLOOR, help=f"lower bound on varpi2 ({VARPI2_FLOOR:g})"
    )
    h = p.add_argument_group("held-out set")
    h.add_argument("--heldout", type=positive_int, default=64, help="held-out initial states (default 64)")
    h.add_argument("--heldout-seed", type=seed_int, default=1000, help="their seed, distinct from --seed's (1000)")
    h.add_argument("--heldout-plant-seed", type=seed_int, default=2000,
                   help="seed of the held-out plants, one per held-out state (2000)")
    h.add_argument("--heldout-t1", type=positive_float, default=heldout.HELDOUT_T1, help="their horizon [s] (10)")
    h.add_argument("--bound", action="append", metavar="FILE.npz",
                   help="bound.npz of `python -m sfftac_jax bound` for the optimality gap ISE / ISE* of a held-out "
                        "set whose states and plants it holds exactly (repeatable; default: the bounds shipped "
                        "for the default held-out sets, tuning/heldout_bound_*.npz)")
    h.add_argument("--heldout-noise-seed", type=seed_int, default=3000,
                   help="seed of the held-out sensor noise, row i keyed fold_in(PRNGKey(seed), i) (3000)")
    h.add_argument("--adversary", type=nonnegative_int, default=3, metavar="K",
                   help="worst-plant search by gradient ascent for the K hardest held-out states (3; 0: off)")
    h.add_argument("--no-deployment", action="store_true",
                   help="skip the deployment check (tuning.deployment.CONDITIONS) and the worst-plant search")
    h.add_argument("--eval-every", type=positive_int, default=5, help="held-out evaluation period, iterations (5)")
    h.add_argument("--checkpoint-every", type=positive_int, default=5, help="checkpoint period, iterations (5)")
    t = p.add_argument_group("test set (scored once, after the run: report.json's test section)")
    t.add_argument("--test", type=count_or_zero, default=None, metavar="N",
                   help="fresh test states, never used for training or selection; every target is scored on them "
                        "for the starting and the tuned parameters and NSFTSMC (default: as many as --heldout; 0: off)")
    t.add_argument("--test-seed", type=seed_int, default=4000, help="seed of the test states (4000)")
    t.add_argument("--test-plant-seed", type=seed_int, default=4100, help="seed of the test plants (4100)")
    t.add_argument("--test-noise-seed", type=seed_int, default=4200, help="seed of the test sets' sensor noise (4200)")
    return p


def configuration(args: argparse.Namespace, init, free: tuple[str, ...], max_t_max: float) -> dict:
    """Every option that changes the result (what --resume must match); --iters may change. (The controller
    is named only when it is not SFFTAC, so that SFFTAC runs keep the configuration of earlier versions.)"""
    config = {
        **({"controller": args.controller} if args.controller != "sfftac" else {}),
        "robot": args.robot,
        "max_t_max": max_t_max if math.isfinite(max_t_max) else None,
        "zeta": args.zeta,
        "plant_spread": args.plant_spread,
        "payload": list(args.payload),
        "heldout_plant_seed": args.heldout_plant_seed,
        "method": args.method,
        "batch": args.batch,
        "seed": args.seed,
        "init": to_dict(init),
        "free": list(free),
        "horizon": args.horizon,
        "w_time": args.w_time,
        "w_band": args.w_band,
        "w_effort": args.w_effort,
        "w_chatter": args.w_chatter,
        "varpi2_floor": args.varpi2_floor,
        "w_tv": args.w_tv,
        "w_tail": args.w_tail,
        "tail_level": args.tail_level,
        **({"continuous_fraction": args.continuous_fraction} if args.continuous_fraction else {}),
        **({"tv_cap": args.tv_cap, "w_tv_cap": args.w_tv_cap} if args.tv_cap is not None else {}),
        "digital": None if digital_loop(args) is None else digital_loop(args).describe(),
        "heldout_noise_seed": args.heldout_noise_seed,
        "heldout": args.heldout,
        "heldout_seed": args.heldout_seed,
        "heldout_t1": args.heldout_t1,
        "eval_every": args.eval_every,
    }
    config["lr" if args.method == "adam" else "sigma0"] = args.lr if args.method == "adam" else args.sigma0
    return config


def training_batch(seed: int, iteration: int, n: int, spread: PlantSpread, robot: str = "two-link") -> tuple:
    """Iteration k's rows (x0s, plants, noise ids): n states from the default distribution (key
    fold_in(PRNGKey(seed), k)) + the cases 1 and 2 (two-link: the paper's), each with a true plant drawn from
    `spread` (key fold_in(that key, PLANT_KEY)) and, on the digital loop, the sensor noise of its id k B + i
    (B rows; keyed fold_in(PRNGKey(seed), id), see CostWeights)."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), iteration)
    x0s = heldout.with_paper_cases(heldout.initial_states(key, n, robot), robot)
    plants = sample_plants(jax.random.fold_in(key, PLANT_KEY), len(x0s), spread, get_robot(robot).true_arm)
    return x0s, plants, iteration * len(x0s) + np.arange(len(x0s), dtype=np.float64)


def check_inputs(args: argparse.Namespace):
    """Everything that can be wrong with the command line, before anything is written."""
    if args.rate is None and (args.noise_q, args.noise_qd) == TRAIN_NOISE:
        args.noise_q, args.noise_qd = 0.0, 0.0  # the continuous loop has exact measurements
    if args.rate is None and args.tv_cap is not None:
        raise UsageError("--tv-cap caps the digital loop's torque variation; --rate continuous has none")
    if args.rate is None and args.continuous_fraction:
        raise UsageError("--continuous-fraction mixes continuous rows into a digital loop's batch; with "
                         "--rate continuous every row is continuous already")
    cls = get_controller(args.controller)
    init = cls.params_class() if args.init is None else load_params(args.init, args.controller)[1]
    robot = resolve_robot(args)
    free = parse_freeze(args.freeze, cls)
    for flag, t1 in (("--horizon", args.horizon), ("--heldout-t1", args.heldout_t1)):
        try:
            save_grid(t1, SAVE_DT)
        except ValueError as e:
            raise UsageError(f"{flag}: {e}") from None
    check_sizes(args)
    if cls.certified:
        start_t_max = t_max(init, args.zeta, robot.n)
        max_t_max = start_t_max if args.max_t_max is None else args.max_t_max
        if start_t_max > max_t_max:
            raise UsageError(
                f"the starting gains' T_max = {start_t_max:.4g} s (zeta = {args.zeta:g}) already exceeds "
                f"--max-t-max {max_t_max:g} s; start from certified gains (--init) or allow a larger bound"
            )
        certificate = Certificate(max_t_max, args.zeta, robot.n)
    elif args.max_t_max is not None:
        raise UsageError(f"--max-t-max: {cls.label} has no fixed-time certificate to keep")
    else:
        max_t_max, certificate = math.inf, NoCertificate()
    if args.bound is not None and not robot.optimality_gap:
        raise UsageError("--bound: the optimality-gap bounds exist for the two-link arm only (docs/bound.md)")
    default_bounds = [p for p in gap.DEFAULT_BOUND_FILES if p.is_file()] if robot.optimality_gap else []
    paths = args.bound if args.bound is not None else default_bounds
    bounds = [gap.load_bound(p) for p in paths]
    reparam = Reparam(init, free, args.varpi2_floor, cls)
    method = make_method(args.method, args.lr, args.sigma0, certificate)
    config = configuration(args, init, free, max_t_max)
    state = None
    if args.resume is not None:
        if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
            raise UsageError(f"--out {args.out!r} differs from --resume {args.resume!r}; a resumed run writes there")
        state = checkpoint.load(Path(args.resume), config, method, reparam.start(), HISTORY_COLUMNS)
        if state["iteration"] > args.iters:
            raise UsageError(f"--iters {args.iters} is below the checkpoint's iteration {state['iteration']}")
        out_arg = args.resume
    elif args.out is None:
        raise UsageError("--out DIR is required (or --resume DIR)")
    else:
        out_arg = args.out
    return init, robot, reparam, certificate, bounds, method, config, state, out_arg


def check_sizes(args: argparse.Namespace) -> None:
    """The held-out, test and training sets fit in memory (montecarlo's estimate, `check_batch_fits`), before
    anything is drawn: 10^12 held-out states otherwise end in an XLA check failure and a C++ stack trace."""
    n_test = args.heldout if args.test is None else args.test
    for flag, n, t1 in (("--heldout", args.heldout, args.heldout_t1), ("--test", n_test, args.heldout_t1),
                        ("--batch", args.batch + 2, args.horizon)):
        try:
            check_batch_fits(n, t1)
        except ValueError as e:
            raise UsageError(f"{flag}: {e}") from None


def write_gains(out: Path, gains: dict, zeta: float, n: int = 2, controller: str = "sfftac") -> None:
    """DIR/gains.json: the gains and, for SFFTAC, their certificate (T_max, T* at zeta and as zeta -> 1, for n
    joints); another controller's file names it ("controller"), so that every command reads it back as its."""
    cls = get_controller(controller)
    params = cls.params_from_dict(gains)
    if cls.certified:
        write_json(out / "gains.json", gains_with_certificate(params, zeta, n))
    else:
        write_json(out / "gains.json", {"controller": controller, **to_dict(params)})


def cost_weights(args: argparse.Namespace) -> CostWeights:
    """The cost's weights and the loop it is measured on (`--rate` and the sensor options), from the options."""
    return CostWeights(args.w_time, args.w_band, args.w_effort, args.w_chatter, args.w_tv, args.w_tail,
                       args.tail_level, digital_loop(args), args.seed, args.continuous_fraction)


def training_tv_reference(args: argparse.Namespace, robot, params, spread: PlantSpread, weights: CostWeights) -> float:
    """The mean normalised torque variation of `params` over the digital rows of the training batches of
    iterations 1..TV_REFERENCE_BATCHES, on the training loop and horizon, with the training noise."""
    tvs = []
    loop = robot.closed_loop(args.controller, params)
    u_max = np.asarray(loop.controller.u_max, np.float64)
    for k in range(1, TV_REFERENCE_BATCHES + 1):
        x0s, plants, ids = training_batch(args.seed, k, args.batch, spread, args.robot)
        rows = np.flatnonzero(digital_rows(len(x0s), weights))
        take = jax.tree.map(lambda a, rows=rows: np.asarray(a)[rows], (x0s, plants))
        m = heldout.evaluate(loop, take, args.horizon, weights.digital, args.seed, noise_ids=ids[rows])
        tvs.append(heldout.normalised_tv(m, u_max))
    return float(np.mean(np.concatenate(tvs)))


def run(args: argparse.Namespace) -> int:
    init, robot, reparam, certificate, bounds, method, config, state, out_arg = check_inputs(args)
    out = prepare_out_dir(out_arg)
    # A signal (Ctrl-C, SIGTERM; sfftac_jax.interrupts) saves the last completed iteration as the checkpoint;
    # before the first checkpoint there is nothing to resume, so the files this run created are removed.
    committed = {"state": state, "t_start": time.perf_counter()}

    def save_on_stop():
        last = committed["state"]
        if last is None:
            io.remove_created_files()
            return
        checkpoint.save(out, dict(last, wall_s=last["wall_s"] + time.perf_counter() - committed["t_start"]))
        write_text(out / "history.csv", history_csv(last["history"]))
        tqdm.write(f"stopped after iteration {last['iteration']}: {out / 'gains.json'} holds the best gains so "
                   f"far; continue with --resume {out}")

    with interrupts.on_stop(save_on_stop):
        return tune(args, out, init, robot, reparam, certificate, bounds, method, state, config, committed)


def tune(args, out, init, robot, reparam, certificate, bounds, method, state, config, committed) -> int:
    """The run itself (see `run`): `committed["state"]` follows the last state a resume can start from."""
    t_start = time.perf_counter()
    weights = cost_weights(args)
    cls = get_controller(args.controller)
    u_max = np.asarray(robot.closed_loop(args.controller, init).controller.u_max, np.float64)
    spread = PlantSpread(args.plant_spread, args.payload)
    x_heldout = heldout.heldout_states(args.heldout_seed, args.heldout, args.robot)
    plants_heldout = (
        None if spread.is_nominal
        else sample_plants(jax.random.PRNGKey(args.heldout_plant_seed), args.heldout, spread, robot.true_arm)
    )
    evaluate = Evaluator(x_heldout, plants_heldout, args.heldout_t1, weights, args.robot, args.heldout_noise_seed,
                         u_max, args.controller)
    train_loop = robot.closed_loop(args.controller, reparam.base)  # the rollouts' loop; theta sets its free keys
    name = args.controller
    say = tqdm.write
    if args.tv_cap is not None:
        reference = cls.params_class()
        say(f"--tv-cap {args.tv_cap:g}: the default parameters' torque variation on the training batches and the "
            f"held-out digital sets ...")
        cap = args.tv_cap * training_tv_reference(args, robot, reference, spread, weights)
        weights = weights._replace(tv_cap=cap, w_tv_cap=args.w_tv_cap)
        caps = evaluate.cap_torque_variation(args.tv_cap, args.w_tv_cap, reference)
        say(f"  caps on the normalised torque variation: training {cap:.4g} /s, "
            + ", ".join(f"{k} {v:.4g} /s" for k, v in caps.items()))

    # Two computations that need nothing of what runs before them start in background threads, so that their
    # compiles overlap the main thread's work (tuning.background): NSFTSMC's held-out scores (its paper
    # parameters; joined after the training) and the first training step (joined at iteration 1). Each is a pure
    # function of its inputs; CMA-ES's step draws from NumPy's global generator (saved and restored around it),
    # which nothing in the main thread touches meanwhile.
    def step_at(k: int, theta, opt_state):
        batch = training_batch(args.seed, k, args.batch, spread, args.robot)
        return method.step(theta, opt_state, reparam, batch, args.horizon, weights, train_loop)

    nsftsmc_future = in_background(lambda: evaluate(init, controller="nsftsmc"))
    first_step = None
    if state is None:
        write_gains(out, to_dict(init), args.zeta, robot.n, name)  # valid best-so-far from the start
        theta = reparam.start()
        opt_state = method.init(theta, args.seed)
        if args.iters >= 1:
            first_step = in_background(lambda: step_at(1, theta, opt_state))
        sets = " and on held-out plants" if plants_heldout is not None else ""
        say(f"evaluating the starting gains on {args.heldout} held-out states{sets} "
            f"(ACCURATE, {args.heldout_t1:g} s) ...")  # fmt: skip
        before = evaluate(init)
        start = evaluate(reparam.to_gains(theta))
        best = {"iteration": None, "gains": to_dict(init), **before}
        if start["cost"] < before["cost"]:
            best = {"iteration": 0, "gains": to_dict(reparam.to_gains(theta)), **start}
            write_gains(out, best["gains"], args.zeta, robot.n, name)
        state = {
            "config": config,
            "iteration": 0,
            "theta": theta,
            "opt_state": opt_state,
            "before": before,
            "best": best,
            "history": [history_row(0, None, start["cost"], best["cost"], None, None, 0,
                                    time.perf_counter() - t_start, certificate.t_max(reparam, theta))],
            "rollouts": 0,
            "wall_s": 0.0,
        }
        write_text(out / "history.csv", history_csv(state["history"]))
        checkpoint.save(out, _with_wall(state, t_start))
        committed["state"], committed["t_start"] = state, t_start
    else:
        say(f"resuming {out} at iteration {state['iteration']}")
    wall0 = state["wall_s"]

    bar = tqdm(total=args.iters, initial=state["iteration"], desc=f"tuning ({args.method})", unit="it")
    try:
        for k in range(state["iteration"] + 1, args.iters + 1):
            if k == 1 and first_step is not None:
                step = first_step.result()
            else:
                step = step_at(k, state["theta"], state["opt_state"])
            best, held = state["best"], None
            if k % args.eval_every == 0 or k == args.iters:
                ev = evaluate(reparam.to_gains(step.theta))
                held = ev["cost"]
                if held < best["cost"]:
                    best = {"iteration": k, "gains": to_dict(reparam.to_gains(step.theta)), **ev}
                    write_gains(out, best["gains"], args.zeta, robot.n, name)
            rollouts = state["rollouts"] + step.rollouts
            wall = wall0 + time.perf_counter() - t_start
            row = history_row(k, step.train_cost, held, best["cost"], step.grad_norm, step.n_dropped, rollouts, wall,
                              certificate.t_max(reparam, step.theta))
            # Commit the iteration in one assignment, so an interrupt leaves a consistent state.
            state = dict(
                state, iteration=k, theta=step.theta, opt_state=step.opt_state, best=best,
                history=state["history"] + [row], rollouts=rollouts,
            )  # fmt: skip
            committed["state"], committed["t_start"] = dict(state, wall_s=wall0), t_start
            write_text(out / "history.csv", history_csv(state["history"]))
            if k % args.checkpoint_every == 0 or k == args.iters:
                checkpoint.save(out, dict(state, wall_s=wall))
            bar.update(1)
            bar.set_postfix(train=f"{step.train_cost:.4g}", heldout=f"{best['cost']:.4g}(best)")
    except KeyboardInterrupt:
        bar.close()
        checkpoint.save(out, dict(state, wall_s=wall0 + time.perf_counter() - t_start))
        write_text(out / "history.csv", history_csv(state["history"]))
        say(f"interrupted after iteration {state['iteration']}: {out / 'gains.json'} holds the best gains so far; "
            f"continue with --resume {out}")  # fmt: skip
        raise
    bar.close()

    say("evaluating NSFTSMC (paper parameters) on the held-out set ...")
    nsftsmc = nsftsmc_future.result()
    wall = wall0 + time.perf_counter() - t_start
    gaps, gap_notes = optimality_gaps(evaluate, bounds, state, nsftsmc)
    for note in gap_notes:
        say(f"note: {note}")
    checks = {} if args.no_deployment else robustness_checks(args, robot, state, evaluate, spread, say, nsftsmc)
    n_test = args.heldout if args.test is None else args.test
    if n_test > 0:
        say(f"scoring every target once on {n_test} test states (seed {args.test_seed}), which neither the "
            f"training nor the selection saw ...")
        # The sets' statistics with the held-out sets' weights (without a --tv-cap hinge, as theirs).
        checks = {**checks, "test": score_test_set(args, n_test, robot, state, spread, evaluate.weights, u_max)}
    wall = wall0 + time.perf_counter() - t_start
    write_outputs(out, args, robot, state, nsftsmc, gaps, evaluate.t, wall, gap_notes, checks)
    checkpoint.save(out, dict(state, wall_s=wall))
    print_summary(out, state, nsftsmc, gaps, args.zeta, robot.n, cls)
    if "deployment" in checks:
        print(f"deployment targets (report.json: deployment): {met_line(checks['deployment']['targets'])}")
    if "test" in checks:
        print(f"every target on the {checks['test']['n']} test states (report.json: test): "
              f"{met_line(checks['test']['targets'])}")
    return 0


def met_line(goals: dict) -> str:
    """'k of n met' and the missed targets' names, of {name: {..., "met": bool}}."""
    missed = [k for k, v in goals.items() if not v["met"]]
    return f"{len(goals) - len(missed)} of {len(goals)} met" + (f"; missed: {', '.join(missed)}" if missed else "")


def _with_wall(state: dict, t_start: float) -> dict:
    return dict(state, wall_s=state["wall_s"] + time.perf_counter() - t_start)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting_errors(run, args)


if __name__ == "__main__":
    raise SystemExit(main())
