"""Prototype: a Monte-Carlo forward pass without lockstep waste, for `benchmarks.throughput --engine queue`.

A vmapped adaptive solve runs every lane for as many iterations as its slowest rollout (one SFFTAC
rollout takes 4.5k..140k Tsit5 steps depending on its initial state), and one rollout at a time
(`montecarlo`'s choice on a CPU) pays the full per-step overhead of a lone 7-state solve. Here each
device keeps `lanes` rollouts in flight, vmapped, and a lane that reaches t1 takes the next initial
state from the queue, so the lanes stay busy until the queue runs dry. Initial states are queued in
decreasing ||z1(0)|| (Spearman 0.94 with the step count on 128 draws), so that the long rollouts
start first and the tail, when lanes fall idle, is made of short ones.

Every lane runs diffrax's own solver step and step-size controller, exactly as `diffeqsolve` does
(same step sequence up to round-off), and saves on the same 0.01 s grid through the solver's dense
interpolation; the metrics are those of `sfftac_jax.batch.rollout_metrics`. The test in
tests/test_benchmarks_smoke.py compares the two. It is a prototype: diffrax's loop internals
(`_clip_to_end`, the NaN handling of y_error) are re-implemented here, not imported.
"""

import functools

import diffrax
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from sfftac_jax.closed_loop import ClosedLoop, initial_state
from sfftac_jax.metrics import TOL, settling_time, steady_state_error
from sfftac_jax.reference import PaperReference
from sfftac_jax.simulate import SAVE_DT, SolverConfig, _as_arrays, _vector_field, save_grid


def _where(pred, a, b):
    """Elementwise select over matching pytrees, pred broadcast over each leaf's trailing axes."""
    def select(x, y):
        x, y = jnp.asarray(x), jnp.asarray(y)
        return jnp.where(jnp.reshape(pred, pred.shape + (1,) * (x.ndim - pred.ndim)), x, y)

    return jax.tree.map(select, a, b)


def queue_metrics_one_device(loop: ClosedLoop, x0s, ts, solver_cfg: SolverConfig, lanes: int, tol: float) -> dict:
    """rollout_metrics for every row of x0s (M, 2n), queued through `lanes` vmapped lanes, in the row order."""
    M = x0s.shape[0]
    G = ts.shape[0]
    t_end = ts[-1]
    terms = diffrax.ODETerm(_vector_field)
    solver = solver_cfg.solver
    controller = solver_cfg.stepsize_controller()
    error_order = solver.error_order(terms)
    t_clip_floor = t_end
    for _ in range(100):  # as diffeqsolve: a tnext within 100 ULP of t1 is rounded to t1
        t_clip_floor = eqxi.prevbefore(t_clip_floor)
    n = x0s.shape[1] // 2
    dt0 = solver_cfg.dt

    def init_lane(k):
        y0 = initial_state(x0s[jnp.minimum(k, M - 1)])
        t0 = jnp.zeros((), y0.dtype)
        tnext = jnp.minimum(t0 + dt0, t_end)
        tnext, cstate = controller.init(terms, t0, tnext, y0, dt0, loop, solver.func, error_order)
        sstate = solver.init(terms, t0, tnext, y0, loop)
        return dict(k=k, tprev=t0, tnext=tnext, y=y0, sstate=sstate, cstate=cstate, made_jump=jnp.array(False),
                    i_save=jnp.array(0), n_steps=jnp.array(0), ok=jnp.array(True))

    def step_lane(lane):
        y1, y_err, dense, sstate1, sres = solver.step(terms, lane["tprev"], lane["tnext"], lane["y"], loop,
                                                      lane["sstate"], lane["made_jump"])
        y_err = jnp.where(jnp.isnan(y_err), jnp.inf, y_err)
        keep, tprev, tnext, made_jump, cstate, cres = controller.adapt_step_size(
            lane["tprev"], lane["tnext"], lane["y"], y1, loop, y_err, error_order, lane["cstate"])
        tprev = jnp.minimum(tprev, t_end)
        clip = tnext > t_clip_floor
        tnext = jnp.where(clip, jnp.where(keep, t_end, tprev + 0.5 * (t_end - tprev)), tnext)
        ok = lane["ok"] & (~keep | (sres == diffrax.RESULTS.successful)) & (cres == diffrax.RESULTS.successful)
        ok = ok & (lane["n_steps"] + 1 < solver_cfg.max_steps)
        interp = solver.interpolation_cls(t0=lane["tprev"], t1=lane["tnext"], **dense)
        new = dict(lane, tprev=tprev, tnext=tnext, y=jnp.where(keep, y1, lane["y"]),
                   sstate=_where(keep, sstate1, lane["sstate"]), cstate=cstate,
                   made_jump=jnp.where(keep, made_jump, lane["made_jump"]), n_steps=lane["n_steps"] + 1, ok=ok)
        return new, interp, keep, lane["tnext"]

    def signals_at(interp, t):
        s = loop.signals(t, interp.evaluate(t))
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in jax.tree.leaves(s)]))
        return s["z1"], s["u"], finite

    def save(carry, interp, keep, step_end):
        """Every grid point in an accepted step, for every lane (a lane may own several)."""

        def pending(c):
            lane, _ = c
            i = jnp.minimum(lane["i_save"], G - 1)
            return keep & (lane["k"] < M) & (lane["i_save"] < G) & (ts[i] <= step_end)

        def body(c):
            lane, out = c
            p = pending(c)
            i = jnp.minimum(lane["i_save"], G - 1)
            z1, u, finite = jax.vmap(signals_at)(interp, ts[i])
            k = jnp.where(p, lane["k"], M)  # out of range: dropped
            out = dict(out)
            out["err"] = out["err"].at[k, i].set(jnp.max(jnp.abs(z1), axis=-1), mode="drop")
            out["sq"] = out["sq"].at[k, i].set(jnp.sum(z1**2, axis=-1), mode="drop")
            out["finite"] = out["finite"].at[k, i].set(finite, mode="drop")
            out["max_abs_u"] = out["max_abs_u"].at[k].max(jnp.abs(u), mode="drop")
            out["final_error"] = out["final_error"].at[jnp.where(i == G - 1, k, M)].set(z1, mode="drop")
            return dict(lane, i_save=lane["i_save"] + p), out

        return jax.lax.while_loop(lambda c: jnp.any(pending(c)), body, carry)

    def refill(state):
        """Lanes whose rollout is over (reached t1 or failed) take the next queued state, or fall idle."""
        lane, out, next_k = state
        done = (lane["k"] < M) & ((lane["tprev"] >= t_end) | ~lane["ok"])
        out = dict(out, ok=out["ok"].at[jnp.where(done, lane["k"], M)].set(lane["ok"], mode="drop"))
        rank = jnp.cumsum(done) - 1
        new_k = jnp.where(done, jnp.minimum(next_k + rank, M), lane["k"])
        fresh = jax.vmap(init_lane)(new_k)
        lane = _where(done, fresh, lane)
        return lane, out, next_k + jnp.sum(done)

    def body(state):
        lane, out, next_k = state
        lane, interp, keep, step_end = jax.vmap(step_lane)(lane)
        lane, out = save((lane, out), interp, keep, step_end)
        done = (lane["k"] < M) & ((lane["tprev"] >= t_end) | ~lane["ok"])
        return jax.lax.cond(jnp.any(done), refill, lambda s: s, (lane, out, next_k))

    out = dict(err=jnp.full((M, G), jnp.nan), sq=jnp.full((M, G), jnp.nan), finite=jnp.zeros((M, G), bool),
               max_abs_u=jnp.zeros((M, n)), final_error=jnp.full((M, n), jnp.nan), ok=jnp.zeros(M, bool))
    lane = jax.vmap(init_lane)(jnp.arange(lanes))
    lane = dict(lane, k=jnp.where(lane["k"] < M, lane["k"], M))
    lane, out, _ = jax.lax.while_loop(lambda s: jnp.any(s[0]["k"] < M), body, (lane, out, jnp.array(lanes)))

    row_finite = out["finite"]
    return {
        "settle_time": jax.vmap(lambda e: settling_time(ts, e, tol))(out["err"]),
        "ise": jnp.trapezoid(out["sq"], ts, axis=-1),
        "final_error": out["final_error"],
        "steady_state_error": jax.vmap(lambda e: steady_state_error(ts, e))(out["err"]),
        "max_abs_u": out["max_abs_u"],
        "err": out["err"],
        "success": out["ok"] & jnp.all(row_finite, axis=1),
        "t_reached": jnp.max(jnp.where(jnp.cumprod(row_finite, axis=1).astype(bool), ts, -jnp.inf), axis=1),
    }


@functools.cache
def _compiled(n_dev: int, G: int, solver_cfg: SolverConfig, lanes: int, tol: float):
    mesh = Mesh(np.array(jax.devices()[:n_dev]), ("d",))

    def per_device(loop, x0s, ts):
        return queue_metrics_one_device(loop, x0s, ts, solver_cfg, lanes, tol)

    return jax.jit(jax.shard_map(per_device, mesh=mesh, in_specs=(PartitionSpec(), PartitionSpec("d"), PartitionSpec()),
                                 out_specs=PartitionSpec("d"), check_vma=False))


def queue_metrics(loop: ClosedLoop, x0s, t1: float, solver: SolverConfig, lanes: int = 64, n_devices: int | None = None,
                  tol: float = TOL, save_dt: float = SAVE_DT, order: bool = True) -> dict[str, np.ndarray]:
    """rollout_metrics of every row of x0s (N, 2n), as NumPy arrays in the row order of x0s.

    The states are dealt to the devices round-robin in decreasing ||z1(0)|| (order=True) or as given.
    """
    x0s = np.asarray(x0s, dtype=np.float64)
    n_dev = n_devices or len(jax.devices())
    N = x0s.shape[0]
    per = -(-N // n_dev)
    q_d0 = np.asarray(PaperReference()(jnp.asarray(0.0))[0])
    perm = np.argsort(-np.linalg.norm(x0s[:, : x0s.shape[1] // 2] - q_d0, axis=1), kind="stable") if order \
        else np.arange(N)
    perm = np.concatenate([perm, np.repeat(perm[-1:], per * n_dev - N)])  # pad with a real state
    dealt = perm.reshape(per, n_dev).T.reshape(-1)  # device d gets sorted states d, d + n_dev, ...
    ts = jnp.asarray(save_grid(t1, save_dt))
    out = _compiled(n_dev, ts.shape[0], solver, lanes, tol)(_as_arrays(loop), jnp.asarray(x0s[dealt]), ts)
    result = {}
    for key, value in out.items():
        value = np.asarray(value)
        back = np.empty((N,) + value.shape[1:], value.dtype)
        first = np.unique(dealt, return_index=True)[1]  # drop the padding copies
        back[dealt[first]] = value[first]
        result[key] = back
    return result
