"""Per-rollout metrics: one rollout reduced to its metrics inside the traced function.

This is the kernel shared by `montecarlo` (which maps it over sharded, chunked batches), the digital
loop (`trajectory_metrics`) and the tuner's held-out evaluation. Each rollout is reduced to its metrics
inside the compiled function, so a batch never materialises N full trajectories on the host.
"""

from jaxtyping import Array, Float

from .closed_loop import ClosedLoop
from .metrics import TOL, ise, peak_abs, settling_time, steady_state_error, tracking_error
from .simulate import ACCURATE, SAVE_DT, SolverConfig, simulate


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
