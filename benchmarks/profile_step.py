"""Where the time of one solver step goes: the vector field alone, diffrax's own overhead, saving, vmapping.

    python -m benchmarks.profile_step [--evals 20000] [--steps-t1 1.0] [--widths 1,32,256,1024]
                                      [--trace DIR] [--out FILE.json]

Measured (CPU seconds of this process, best of --repeats, so that other load on the machine matters less):
- the closed loop's vector field at batch 1 and vmapped over W states, inside a fori_loop (no dispatch),
  per call and state;
- the compiled HLO of the vector field: its top-level kernels (fusions, dots) and transcendental op counts;
- the vector field's value with its reverse-mode pullback (VJP), and its forward-mode derivative along 13
  tangents (what the tuner's gradients pay per call);
- the accepted steps of 10 s SFFTAC rollouts with ACCURATE (Tsit5) and STIFF (Rodas5P) over a sample of
  the default distribution (--step-sample);
- XLA's float64 exp, log, sin and x**0.7 alone, per element over 4096 elements (what the vector field's
  transcendental ops would cost if they were the limit);
- one Tsit5 solve (rtol = atol = 1e-9) from a hard initial state, per step, with and without the
  SaveAt(ts, fn) grid, and the same solve of a trivial linear vector field of the same size, whose
  per-step time is diffrax's own overhead; and the same SFFTAC solve with STIFF's Rodas5P, per step.
--trace DIR also writes a jax.profiler trace of one rollout (open it with TensorBoard or Perfetto).
"""

import argparse
import collections
import re
import time

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import diffrax  # noqa: E402
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import count_or_zero, positive_float, positive_int  # noqa: E402
from sfftac_jax.closed_loop import paper_closed_loop  # noqa: E402
from sfftac_jax.initial_states import sample_initial_states  # noqa: E402
from sfftac_jax.simulate import ACCURATE, STIFF, as_traced, save_grid, simulate  # noqa: E402

from .common import add_common_args, check_out, int_list, save, script, script_parser, table  # noqa: E402

HARD_STATE = (2.95, -1.16, -0.84, 0.85, 0.0, 0.0, 0.0)
"""An initial state of ~30k ACCURATE steps over 10 s (draw 0 of the default distribution, seed 0)."""
TRANSCENDENTAL = ("exponential", "log", "sine", "cosine", "tanh", "rsqrt", "sqrt", "power", "divide")


def cpu_best(fn, repeats: int) -> float:
    """Least CPU seconds of this process over `repeats` calls of fn (after one warm-up call)."""
    jax.block_until_ready(fn())
    best = np.inf
    for _ in range(repeats):
        start = time.process_time()
        jax.block_until_ready(fn())
        best = min(best, time.process_time() - start)
    return best


def hlo_counts(fn, *args) -> dict:
    """Top-level kernels of the compiled ENTRY computation and transcendental ops anywhere in it."""
    hlo = jax.jit(fn).lower(*args).compile().as_text()
    entry = hlo[hlo.index("ENTRY"):]
    top = collections.Counter(re.findall(r"= \S+ (\w+)\(", entry))
    ops = collections.Counter(re.findall(r"= \S+ (\w+)\(", hlo))
    return {"entry_kernels": {k: v for k, v in top.items() if k not in ("parameter", "constant", "bitcast")},
            "transcendental_ops": {k: ops[k] for k in TRANSCENDENTAL if ops[k]}}


@eqx.filter_jit
def _solve(vf, y0, ts, loop, grid: bool, solver=None, tol: float = 1e-9):
    saveat = diffrax.SaveAt(ts=ts, fn=lambda t, y, a: a.signals(t, y)) if grid else diffrax.SaveAt(t1=True)
    sol = diffrax.diffeqsolve(diffrax.ODETerm(vf), solver or diffrax.Tsit5(), 0.0, ts[-1], 1e-4, y0, args=loop,
                              stepsize_controller=diffrax.PIDController(rtol=tol, atol=tol), saveat=saveat,
                              max_steps=2_000_000, throw=False)
    return sol.stats["num_steps"], sol.ys


def build_parser() -> argparse.ArgumentParser:
    p = script_parser("profile_step", __doc__)
    p.add_argument("--evals", type=positive_int, default=20000, help="vector-field calls per timing (20000)")
    p.add_argument("--widths", type=int_list, default=[1, 32, 256, 1024], help="vmap widths (default 1,32,256,1024)")
    p.add_argument("--steps-t1", type=positive_float, default=1.0, help="horizon of the timed solves [s] (1)")
    p.add_argument("--step-sample", type=count_or_zero, default=128, metavar="N",
                   help="count the accepted ACCURATE steps of 10 s rollouts from every 8th of 8N default draws "
                        "(default 128, i.e. of the 1024 side-by-side states; 0 skips)")
    p.add_argument("--no-stiff", dest="stiff", action="store_false",
                   help="skip the STIFF (Rodas5P) rows and step counts (their compiles are most of a short run)")
    p.add_argument("--trace", metavar="DIR", help="write a jax.profiler trace of one 10 s rollout here")
    add_common_args(p, "profile_step")
    return p


@script
def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    out = check_out(args.out)
    loop = as_traced(paper_closed_loop())
    y = jnp.asarray(HARD_STATE)
    rows = []

    n = args.evals
    loop_rhs = jax.jit(lambda y: jax.lax.fori_loop(0, n, lambda i, y: y + 1e-12 * loop.vector_field(i * 1e-4, y), y))
    rows.append({"what": "vector field, batch 1", "us": 1e6 * cpu_best(lambda: loop_rhs(y), args.repeats) / n})
    for w in args.widths:
        X = jnp.tile(y, (w, 1))
        T = jnp.linspace(0.0, 1.0, w)
        reps = max(10, n // w)
        f = jax.jit(lambda X, T=T, reps=reps: jax.lax.fori_loop(
            0, reps, lambda i, X: X + 1e-12 * jax.vmap(loop.vector_field)(T + i * 1e-4, X), X))
        rows.append({"what": f"vector field, vmap width {w}",
                     "us": 1e6 * cpu_best(lambda f=f, X=X: f(X), args.repeats) / (reps * w)})

    # What a gradient pays per vector-field call: reverse mode (value + pullback of one cotangent) and forward
    # mode with the tuner's 13 tangents (jacfwd-style, vmapped jvp), both differentiating w.r.t. the state.
    def vjp_call(i, y):
        value, pullback = jax.vjp(lambda y: loop.vector_field(i * 1e-4, y), y)
        return y + 1e-12 * (value + pullback(value)[0])

    def jvp13_call(i, y):
        tangents = jnp.eye(13, y.size)
        _, out = jax.vmap(lambda v: jax.jvp(lambda y: loop.vector_field(i * 1e-4, y), (y,), (v,)))(tangents)
        return y + 1e-12 * out.sum(0)

    for name, body in (("reverse mode (value + VJP)", vjp_call), ("forward mode, 13 state tangents", jvp13_call)):
        f = jax.jit(lambda y, body=body: jax.lax.fori_loop(0, n, body, y))
        rows.append({"what": f"vector field, {name}", "us": 1e6 * cpu_best(lambda f=f: f(y), args.repeats) / n})

    x = jnp.linspace(0.1, 2.0, 4096)
    for name, op in (("exp", jnp.exp), ("log", jnp.log), ("sin", jnp.sin), ("x**0.7", lambda v: v**0.7)):
        reps = max(10, n // 10)
        f = jax.jit(lambda x, op=op, reps=reps: jax.lax.fori_loop(0, reps, lambda i, v: 0.5 * op(v) + 0.6, x))
        rows.append({"what": f"float64 {name}, per element of 4096",
                     "us": 1e6 * cpu_best(lambda f=f: f(x), args.repeats) / (reps * x.size)})

    ts = jnp.asarray(save_grid(args.steps_t1))
    linear = lambda t, y, a: -1e5 * (1.0 + 0.5 * jnp.sin(t)) * y  # noqa: E731  (stiff enough to take many steps)
    sfftac = lambda t, y, a: a.vector_field(t, y)  # noqa: E731
    for name, vf, grid in [("diffrax overhead (linear field)", linear, False), ("  + saving on the grid", linear, True),
                           ("SFFTAC solve, no grid", sfftac, False), ("SFFTAC solve with the grid", sfftac, True)]:
        steps = int(_solve(vf, y, ts, loop, grid)[0])
        seconds = cpu_best(lambda vf=vf, grid=grid: _solve(vf, y, ts, loop, grid), args.repeats)
        rows.append({"what": f"Tsit5 step: {name}", "steps": steps, "us": 1e6 * seconds / steps})
    stiff = STIFF.solver
    for name, grid in [("SFFTAC solve, no grid", False), ("SFFTAC solve with the grid", True)] if args.stiff else []:
        steps = int(_solve(sfftac, y, ts, loop, grid, stiff, STIFF.rtol)[0])
        seconds = cpu_best(lambda grid=grid: _solve(sfftac, y, ts, loop, grid, stiff, STIFF.rtol), args.repeats)
        rows.append({"what": f"STIFF (Rodas5P {STIFF.rtol:g}) step: {name}", "steps": steps,
                     "us": 1e6 * seconds / steps})

    print(table(rows, [("what", "what", ""), ("us", "us (CPU) per call, step or element", ".3f"),
                       ("steps", "steps", "d")]))
    counts = hlo_counts(lambda t, y: loop.vector_field(t, y), jnp.asarray(0.3), y)
    print("vector field HLO:", counts)
    step_counts = None
    if args.step_sample > 0:
        x0s = np.asarray(sample_initial_states(jax.random.PRNGKey(args.seed), 8 * args.step_sample))[::8]
        step_counts = {}
        for tier, solver in (("accurate", ACCURATE), ("stiff", STIFF))[: 2 if args.stiff else 1]:
            count = jax.jit(lambda xs, solver=solver: jax.lax.map(
                lambda x0: simulate(paper_closed_loop(), x0, 10.0, solver=solver).num_steps, xs))
            steps = np.asarray(count(x0s))
            step_counts[tier] = {"n": int(steps.size), "mean": float(steps.mean()), "median": float(np.median(steps)),
                                 "min": int(steps.min()), "max": int(steps.max())}
            print(f"accepted {tier.upper()} steps per 10 s SFFTAC rollout:", step_counts[tier])
    if args.trace:
        with jax.profiler.trace(args.trace):
            jax.block_until_ready(simulate(paper_closed_loop(), y[:4], 10.0).q)
        print(f"wrote a jax.profiler trace to {args.trace}")
    config = {k: v for k, v in vars(args).items() if k != "out"}
    save(out, "profile_step", config, rows, vector_field_hlo=counts, step_counts=step_counts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
