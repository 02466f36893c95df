"""Per-rollout metrics over a batch of initial states, in one jit-compiled, vmapped call.

This is the kernel shared by `montecarlo` (which adds sharding and chunking) and the tuner's
evaluation. Each rollout is reduced to its metrics inside the compiled function, so a batch
never materialises N full trajectories on the host.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .closed_loop import ClosedLoop
from .metrics import TOL, ise, peak_abs, settling_time, steady_state_error, tracking_error
from .simulate import ACCURATE, SAVE_DT, SolverConfig, as_traced, simulate


def rollout_metrics(
    loop: ClosedLoop,
    x0: Float[Array, " 2n"],
    t1: float = 10.0,
    *,
    solver: SolverConfig = ACCURATE,
    tol: float = TOL,
    save_dt: float = SAVE_DT,
) -> dict[str, Array]:
    """One rollout reduced to: settle_time (), ise (), final_error (n,) = z1(t1),
    steady_state_error (), max_abs_u (n,), err (N,) = max_i |z1_i| on the saved grid,
    success (), t_reached ()."""
    return trajectory_metrics(simulate(loop, x0, t1, solver=solver, save_dt=save_dt), tol)


def trajectory_metrics(traj, tol: float = TOL) -> dict[str, Array]:
    """The metrics of `rollout_metrics` from a saved Trajectory (shared with the digital loop's)."""
    err = tracking_error(traj.z1)
    return {
        "settle_time": settling_time(traj.t, err, tol),
        "ise": ise(traj.t, traj.z1),
        "final_error": traj.z1[-1],
        "steady_state_error": steady_state_error(traj.t, err),
        "max_abs_u": peak_abs(traj.u),
        "err": err,
        "success": traj.success,
        "t_reached": traj.t_reached,
    }


@eqx.filter_jit
def _batch(loop, x0s, t1, solver, tol, save_dt):
    return jax.vmap(lambda x0: rollout_metrics(loop, x0, t1, solver=solver, tol=tol, save_dt=save_dt))(x0s)


def batch_metrics(
    loop: ClosedLoop,
    x0s: Float[Array, "B 2n"],
    t1: float = 10.0,
    *,
    solver: SolverConfig = ACCURATE,
    tol: float = TOL,
    save_dt: float = SAVE_DT,
) -> dict[str, Array]:
    """`rollout_metrics` for every row of x0s, each output with a leading batch axis B."""
    return _batch(as_traced(loop), jnp.asarray(x0s, dtype=jnp.float64), t1, solver, tol, save_dt)
