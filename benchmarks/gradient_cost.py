"""Cost of the tuner's value-and-gradient against the forward cost of the same batch, and its memory, per horizon.

    python -m benchmarks.gradient_cost [--horizons 1,2,5,10] [--batch 8] [--solver accurate|stiff|fast]
                                       [--modes forward,reverse,forward_mode,tuner,tuner_direct,cvodes]
                                       [--varpi2 V]
                                       [--cvodes-rtol R] [--checkpoints N] [--tuner-loop digital|continuous]
                                       [--out FILE.json]

The cost is the tuner's core objective, mean ISE over a batch of initial states (the paper's two cases first, then
draws from the Monte-Carlo default distribution), as a function of the 12 tuned gains. Modes: `forward` the value
alone; `reverse` jax.value_and_grad through diffrax's RecursiveCheckpointAdjoint (reverse mode, checkpointed);
`forward_mode` jax.jacfwd through diffrax.ForwardMode (one tangent per gain); `tuner` the tuner's own batch
value-and-gradient, `tuning.objective.batch_gradient` (its cost J, its solve and varpi2 floor, forward-mode, one
state at a time per device on the continuous loop, a device's rows in one vmap on the digital loop), with
`tuner_forward` = `tuning.objective.candidate_costs` of the same batch and gains as its forward cost, and
`tuner_reverse` the same per-state cost and robust mean with reverse-mode gradients; `tuner_direct` the tuner's
forward mode with the tangents pushed through the digital plant one by one instead of through each tick's Jacobian
(docs/digital.md, "Gradients"); all four only when `tuning` is importable, by default on the tuner's default loop
and cost, the 1 kHz digital loop with sensor noise, `--tuner-loop continuous` for the exact loop; `cvodes` the
same mean ISE and its gradient by CasADi + CVODES (BDF, Newton) forward sensitivities, `Function.map` over one
thread per core (benchmarks/model_casadi.py), at rtol = atol = --cvodes-rtol; its row gives the gradient's
relative difference to forward_mode's and forward_mode's time as a multiple of it (`x_cvodes`). Memory is XLA's
buffer assignment for the compiled program (arguments + outputs + temporaries, `Compiled.memory_analysis()`), i.e.
the program allocates; for the tuner modes, of the program one device runs over its share of the batch. The
fraction of finite gradient entries is reported (the gradient hazard of docs/tuning.md). --checkpoints sets
RecursiveCheckpointAdjoint's checkpoint count for the reverse modes (default diffrax's, about log2(max_steps),
which re-runs steps in the backward pass; more checkpoints trade memory for fewer re-runs).
"""

import argparse
import concurrent.futures
import dataclasses
import functools
import time
from typing import NamedTuple

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sfftac_jax import PAPER_CASES  # noqa: E402
from sfftac_jax.cli import positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.gains import GAIN_KEYS  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.metrics import ise  # noqa: E402
from sfftac_jax.simulate import SolverConfig, as_traced, simulate  # noqa: E402

from .common import (  # noqa: E402
    SOLVERS,
    add_common_args,
    check_out,
    choice_list,
    float_list,
    save,
    script,
    script_parser,
    table,
    timed,
)
from .model_numpy import loop_parameters  # noqa: E402

TUNED_KEYS = ("k1", "k2", "k3", "lambda1", "lambda2", "lambda3", "gamma1", "gamma2", "c1", "c2", "c3", "c4")
"""The gains the tuner optimises (issue 4)."""

MODES = ("forward", "reverse", "forward_mode", "tuner", "tuner_direct", "cvodes")
TUNER_MODES = ("tuner_forward", "tuner")
mode_list = choice_list(MODES, "mode")


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("gradient_cost", __doc__)
    p.add_argument("--horizons", type=float_list, default=[1.0, 2.0, 5.0, 10.0], metavar="T,T,...",
                   help="horizons t1 [s], multiples of 0.01 (default 1,2,5,10)")
    p.add_argument("--batch", type=positive_int, default=8, help="initial states per cost (default 8)")
    p.add_argument("--solver", choices=sorted(SOLVERS), default="accurate", help="default: accurate")
    p.add_argument("--modes", type=mode_list, default=list(MODES), metavar="M,M,...",
                   help=f"any of {','.join(MODES)} (default all; 'tuner' also runs tuner_forward and tuner_reverse; "
                        "'tuner_direct' adds the tuner's gradient with the tangents pushed through the digital plant "
                        "one by one, without its Jacobian)")
    p.add_argument("--varpi2", type=positive_float, default=None,
                   help="varpi2 of the loop (default the paper's 1e-3, where gradients explode; "
                        "the tuner's floor is 0.03)")
    p.add_argument("--tuner-loop", choices=("digital", "continuous"), default="digital",
                   help="the loop and cost of the tuner modes: digital, the tuner's default run (1 kHz, sensor "
                        "noise, its default weights); continuous, the exact continuous loop with the cost's "
                        "plain weights (the tuner before the digital default). Default digital")
    p.add_argument("--no-tuner-memory", dest="memory", action="store_false",
                   help="skip the tuner modes' memory (XLA's analysis of a second compile of each program)")
    p.add_argument("--cvodes-rtol", type=positive_float, default=1e-8, help="rtol = atol of the cvodes mode (1e-8)")
    p.add_argument("--checkpoints", type=positive_int, default=None,
                   help="checkpoints of the reverse modes' RecursiveCheckpointAdjoint (default: diffrax's)")
    p.add_argument("--budget", type=positive_float, default=120.0,
                   help="stop repeating a configuration once its runs took this many seconds (default 120)")
    add_common_args(p, "gradient_cost")
    return p


def batch_states(seed: int, n: int) -> np.ndarray:
    """The paper's two cases, then draws from the default distribution: (n, 4)."""
    cases = np.array([PAPER_CASES[1], PAPER_CASES[2]])
    draws = np.asarray(sample_initial_states(jax.random.PRNGKey(seed), max(n - 2, 0)))
    return np.concatenate([cases, draws])[:n]


def make_cost(loop, t1: float, solver: SolverConfig):
    """theta (12,) in TUNED_KEYS order, x0s (B, 4) -> mean ISE over the batch."""

    def cost(theta, x0s):
        gains = eqx.tree_at(lambda g: [getattr(g, k) for k in TUNED_KEYS], loop.controller.gains, list(theta))
        tuned = eqx.tree_at(lambda l: l.controller.gains, loop, gains)
        def one(x0):
            # ISE straight from the trajectory: rollout_metrics's settling time does not trace under reverse mode.
            traj = simulate(tuned, x0, t1, solver=solver)
            return ise(traj.t, traj.z1)

        return jnp.mean(jax.vmap(one)(x0s))

    return cost


class _ReverseStateGradient(NamedTuple):
    """The tuner's per-state cost and gradient, but by reverse mode (RecursiveCheckpointAdjoint)."""

    t1: float
    weights: object
    solver: SolverConfig
    static: object = None  # the loop's static half (sfftac_jax.montecarlo.split_loop)

    def __call__(self, args, row):
        from tuning.objective import rollout_cost

        theta, reparam, dynamic = args
        loop = eqx.combine(dynamic, self.static)
        x0, plant, *rest = row  # (x0, plant) or (x0, plant, noise id), as the tuner's rows
        noise_id = rest[0] if rest else 0
        (J, ok), grad = jax.value_and_grad(
            lambda th: rollout_cost(reparam.apply(th, loop), x0, plant, self.t1, self.weights, self.solver,
                                    noise_id),
            has_aux=True,
        )(theta)
        return {"cost": J, "grad": grad, "success": ok}


def _mapped(fn, lanes: int | None = None):
    # The class is part of the key: equal NamedTuples of different classes compare (and hash) equal.
    return _mapped_cached(type(fn), fn, lanes)


@functools.cache
def _mapped_cached(kind: type, fn, lanes: int | None):
    return jax.jit(lambda args, xs: jax.lax.map(lambda x0: fn(args, x0), xs, batch_size=lanes))


def map_states_per_device(fn, args, rows, lanes: int | None = None) -> dict:
    """Like sfftac_jax.montecarlo.map_states (`lanes` states at a time on each device), but with one jitted call per
    device, each from its own thread, instead of shard_map: diffrax's reverse mode (equinox's
    closure_convert in the checkpointed loop) fails inside shard_map with check_vma=False. Threads, because
    calls dispatched from one thread ran one after the other on the CPU devices (measured: 13.7x forward
    against 7x for the same work on one device)."""
    devices = jax.devices()
    n = len(jax.tree.leaves(rows)[0])
    blocks = [jax.tree.map(lambda a, idx=idx: np.asarray(a, np.float64)[idx], rows)
              for idx in np.array_split(np.arange(n), len(devices))]
    mapped = _mapped(fn, lanes)

    def run(block_device):
        b, d = block_device
        return jax.block_until_ready(mapped(jax.device_put(args, d), jax.device_put(b, d)))

    with concurrent.futures.ThreadPoolExecutor(len(devices)) as pool:
        outs = list(pool.map(run, [(b, d) for b, d in zip(blocks, devices, strict=True) if len(jax.tree.leaves(b)[0])]))
    return {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}


def tuner_programs(t1: float, x0s, checkpoints: int | None = None, loop_kind: str = "digital") -> dict:
    """mode -> (call, per-state fn, its args, its rows, lanes), through `tuning`; {} if it is absent.

    call() returns (value, grad or None). tuner_forward: `candidate_costs` of the starting gains; tuner:
    `batch_gradient` (forward mode); tuner_reverse: the same per-state cost, solve and robust mean, with
    reverse-mode gradients. fn(args, row) is the per-state program each device maps over its rows, `lanes`
    of them vmapped together as the tuner does (`tuning.objective.part_lanes`), for its memory.
    loop_kind: "digital", the cost of the tuner's default run (its default options: the 1 kHz loop with
    sensor noise, one noise id per row); "continuous", the exact loop with CostWeights()'s weights.
    """
    try:
        from tuning.objective import (
            TRAIN_SOLVER,
            CandidateCost,
            CostWeights,
            StateGradient,
            batch_gradient,
            candidate_costs,
            part_lanes,
            robust_mean,
        )
        from tuning.optimize_gains import build_parser as tuner_parser
        from tuning.optimize_gains import cost_weights
        from tuning.params import Reparam
    except ImportError:
        return {}
    from sfftac_jax.gains import SFFTACGains
    from sfftac_jax.montecarlo import split_loop
    from sfftac_jax.plant import paper_true_arm
    from sfftac_jax.uncertainty import batch_of

    reparam = Reparam(SFFTACGains())
    loop = paper_closed_loop("sfftac", reparam.base)
    batch = (np.asarray(x0s, np.float64), batch_of(paper_true_arm(), len(x0s)))  # the nominal true plant
    theta = reparam.start()
    if loop_kind == "digital":
        weights = cost_weights(tuner_parser().parse_args([]))
        batch = (*batch, np.arange(len(x0s)))  # each row's own sensor noise
    else:
        weights = CostWeights()
    reverse_solver = dataclasses.replace(TRAIN_SOLVER, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints))
    dynamic, static = split_loop(loop)
    reverse_fn = _ReverseStateGradient(t1, weights, reverse_solver, static)
    lanes = part_lanes(weights, len(x0s))  # the tuner's own: a device's digital rows in one vmap
    grad_args = (jnp.asarray(theta), reparam, dynamic)

    def forward_mode():
        g = batch_gradient(theta, reparam, batch, t1, weights, loop)
        return g.cost, g.grad

    direct_fn = StateGradient(t1, weights, static=static, plant_jacobian=False)

    def mapped_mode(fn):
        """The robust mean of fn's per-row cost and gradient, each device mapping its rows."""
        def call():
            out = map_states_per_device(fn, grad_args, batch, lanes)
            g = robust_mean(out["cost"], out["grad"], out["success"], weights.tail, weights.tail_level)
            return g.cost, g.grad
        return call

    triples = (np.repeat(theta[None], len(x0s), axis=0), *batch)
    return {
        "tuner_forward": (lambda: (candidate_costs(theta[None], reparam, batch, t1, weights, loop)[0], None),
                          CandidateCost(t1, weights, static=static), (reparam, dynamic), triples, lanes),
        "tuner": (forward_mode, StateGradient(t1, weights, static=static), grad_args, batch, lanes),
        "tuner_direct": (mapped_mode(direct_fn), direct_fn, grad_args, batch, lanes),
        "tuner_reverse": (mapped_mode(reverse_fn), reverse_fn, grad_args, batch, lanes),
    }


def per_device_memory(fn, args, rows, lanes: int | None = None) -> dict:
    """XLA's buffer sizes of the program one device runs: fn mapped over its share of the rows."""
    n = len(jax.tree.leaves(rows)[0])
    share = jax.tree.map(lambda a: np.asarray(a, dtype=np.float64)[: -(-n // len(jax.devices()))], rows)
    return memory_bytes(_mapped(fn, lanes).lower(args, share).compile())


def programs(loop, t1: float, solver: SolverConfig, modes: list[str], checkpoints: int | None = None) -> dict:
    """mode -> jitted function of (theta, x0s)."""
    reverse_solver = dataclasses.replace(solver, adjoint=diffrax.RecursiveCheckpointAdjoint(checkpoints))
    cost = make_cost(loop, t1, solver)
    reverse_cost = make_cost(loop, t1, reverse_solver)
    forward_solver = SolverConfig(solver=solver.solver, rtol=solver.rtol, atol=solver.atol, dt=solver.dt,
                                  max_steps=solver.max_steps, adjoint=diffrax.ForwardMode())
    forward_cost = make_cost(loop, t1, forward_solver)

    def value_and_jacfwd(theta, x0s):
        # has_aux returns the primal value computed alongside the tangents, so the rollout runs once.
        jac, value = jax.jacfwd(lambda th: (forward_cost(th, x0s),) * 2, has_aux=True)(theta)
        return value, jac

    fns = {
        "forward": eqx.filter_jit(cost),
        "reverse": eqx.filter_jit(jax.value_and_grad(reverse_cost)),
        "forward_mode": eqx.filter_jit(value_and_jacfwd),
    }
    return {m: fns[m] for m in modes if m in fns}


def memory_bytes(compiled) -> dict:
    """XLA's buffer sizes of a compiled program: arguments, outputs, temporaries and their sum."""
    try:
        m = getattr(compiled, "compiled", compiled).memory_analysis()  # equinox wraps jax's Compiled
    except (AttributeError, NotImplementedError):
        return {}
    if m is None:
        return {}
    sizes = {k: int(getattr(m, f"{k}_size_in_bytes", 0)) for k in ("argument", "output", "temp", "generated_code")}
    sizes["peak"] = sizes["argument"] + sizes["output"] + sizes["temp"]
    return sizes


def _forward_of(mode: str) -> str:
    """The forward mode a mode's time is divided by."""
    return "tuner_forward" if mode.startswith("tuner") else "forward"


def _compare_gradients(rows: list[dict]) -> None:
    """Reverse against forward mode of the same cost: the max relative difference of the gradients."""
    by_mode = {r["mode"]: r for r in rows}
    for a, b in (("reverse", "forward_mode"), ("tuner_reverse", "tuner"), ("cvodes", "forward_mode")):
        if a in by_mode and b in by_mode:
            ga, gb = np.asarray(by_mode[a]["grad"]), np.asarray(by_mode[b]["grad"])
            with np.errstate(invalid="ignore"):
                by_mode[a]["grad_rel_diff_to_" + b] = float(np.max(np.abs(ga - gb)) / np.max(np.abs(gb)))


def _row(t1, mode, batch, compile_s, times, value, grad, memory) -> dict:
    grad = None if grad is None else np.concatenate([np.ravel(g) for g in jax.tree.leaves(grad)])
    return {
        "t1": t1, "mode": mode, "batch": batch, "compile_s": compile_s, "run_s": times, "best_s": min(times),
        "value": float(value), "grad": grad,
        "finite_fraction": None if grad is None else float(np.mean(np.isfinite(grad))),
        "memory_bytes": memory, "peak_mib": memory["peak"] / 2**20 if "peak" in memory else None,
    }


@script
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    out = check_out(args.out)
    loop = paper_closed_loop()
    if args.varpi2 is not None:
        loop = eqx.tree_at(lambda l: l.controller.gains.varpi2, loop, args.varpi2)
    P = loop_parameters(loop)
    loop = as_traced(loop)
    solver = SOLVERS[args.solver]
    x0s = jnp.asarray(batch_states(args.seed, args.batch))
    theta = jnp.array([float(getattr(loop.controller.gains, k)) for k in TUNED_KEYS])

    rows = []
    for t1 in tqdm(args.horizons, desc="gradient_cost", unit="horizon"):
        for mode, fn in programs(loop, t1, solver, args.modes, args.checkpoints).items():
            start = time.perf_counter()
            compiled = fn.lower(theta, x0s).compile()
            compile_s = time.perf_counter() - start
            times, result = timed(lambda compiled=compiled: compiled(theta, x0s), args.repeats, args.budget)
            value, grad = (result, None) if mode == "forward" else result
            rows.append(_row(t1, mode, args.batch, compile_s, times, value, grad, memory_bytes(compiled)))
        if "tuner" in args.modes or "tuner_direct" in args.modes:
            for mode, (call, fn, fn_args, fn_rows, lanes) in tuner_programs(t1, np.asarray(x0s), args.checkpoints,
                                                                     args.tuner_loop).items():
                if mode == "tuner_direct" and mode not in args.modes:
                    continue
                start = time.perf_counter()
                call()  # the first call compiles (tuning caches the compiled function)
                first_s = time.perf_counter() - start
                times, (value, grad) = timed(call, args.repeats, args.budget)
                memory = per_device_memory(fn, fn_args, fn_rows, lanes) if args.memory else {}
                rows.append(_row(t1, mode, args.batch, first_s - min(times), times, value, grad, memory))
        if "cvodes" in args.modes:
            from .model_casadi import ise_value_and_gradient

            g0 = np.asarray(theta)
            idx = [GAIN_KEYS.index(k) for k in TUNED_KEYS]
            start = time.perf_counter()
            call = ise_value_and_gradient(np.asarray(x0s), P, t1, idx, threads=len(jax.devices()),
                                          rtol=args.cvodes_rtol)
            build_s = time.perf_counter() - start
            times, (value, grad) = timed(lambda call=call, g0=g0: call(g0), args.repeats, args.budget)
            rows.append(_row(t1, "cvodes", args.batch, build_s, times, value, grad, {}))
        for r in rows:
            base = next((b for b in rows if b["t1"] == r["t1"] and b["mode"] == _forward_of(r["mode"])), None)
            r["ratio_to_forward"] = r["best_s"] / base["best_s"] if base else None
        _compare_gradients([r for r in rows if r["t1"] == t1])
        here = {r["mode"]: r for r in rows if r["t1"] == t1}
        if "cvodes" in here:
            for r in here.values():
                r["x_cvodes"] = r["best_s"] / here["cvodes"]["best_s"]

    print(table(rows, [("t1", "t1 s", "g"), ("mode", "mode", ""), ("compile_s", "compile s", ".1f"),
                       ("best_s", "run s", ".3f"), ("ratio_to_forward", "x forward", ".2f"),
                       ("x_cvodes", "x cvodes", ".2f"),
                       ("peak_mib", "peak MiB", ".1f"), ("finite_fraction", "finite grad", ".2f")]))
    if "tuner" in args.modes and not tuner_programs(args.horizons[0], np.asarray(x0s)):
        print("tuner mode skipped: tuning.objective is not importable")
    config = {"horizons": args.horizons, "batch": args.batch, "solver": args.solver, "modes": args.modes,
              "varpi2": args.varpi2, "cvodes_rtol": args.cvodes_rtol, "tuner_loop": args.tuner_loop,
              "checkpoints": args.checkpoints, "seed": args.seed, "repeats": args.repeats, "tuned_keys": TUNED_KEYS,
              "cost": "mean ISE over the batch, paper loop, disturbance and saturation on",
              "x0": np.asarray(x0s)}
    save(out, "gradient_cost", config, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
