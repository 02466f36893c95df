"""The metrics every output shares (defined in docs/metrics.md).

All are pure jnp functions of a saved trajectory, so they jit, vmap and (ISE) differentiate.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

TOL = 0.01
"""Default settling tolerance [rad]."""

STEADY_WINDOW = 2.0
"""Steady-state error is the RMS of err over the last 2 s: [8, 10] s for t1 = 10 s."""


def tracking_error(z1: Float[Array, "N n"]) -> Float[Array, " N"]:
    """err(t) = max_i |z1_i(t)|; +inf where any z1_i is not finite.

    The guard is not redundant: under vmap, XLA's CPU max-reduction can return -inf for a row of NaN
    (measured: a diverged digital rollout then "settled" at 0.18 s), so NaN must not reach the max.
    """
    finite = jnp.all(jnp.isfinite(z1), axis=-1)
    return jnp.where(finite, jnp.max(jnp.abs(jnp.where(jnp.isfinite(z1), z1, 0.0)), axis=-1), jnp.inf)


def settling_time(t: Float[Array, " N"], err: Float[Array, " N"], tol: float = TOL) -> Float[Array, ""]:
    """Earliest grid time from which err <= tol at every later grid time; inf if err > tol at t1.

    Non-finite err counts as outside the band (a diverged rollout never settles).
    """
    outside = ~(err <= tol)
    idx = jnp.arange(t.shape[0])
    last_out = jnp.max(jnp.where(outside, idx, -1))
    first_in = last_out + 1
    return jnp.where(first_in < t.shape[0], t[jnp.minimum(first_in, t.shape[0] - 1)], jnp.inf)


def ise(t: Float[Array, " N"], z1: Float[Array, "N n"]) -> Float[Array, ""]:
    """ISE = integral of ||z1||^2 dt over [0, t1], trapezoidal rule on the saved grid [rad^2 s]."""
    return jnp.trapezoid(jnp.sum(z1**2, axis=-1), t)


def ise_per_joint(t: Float[Array, " N"], z1: Float[Array, "N n"]) -> Float[Array, " n"]:
    """integral of z1_i^2 dt for each joint, trapezoidal rule on the saved grid."""
    return jnp.trapezoid(z1**2, t, axis=0)


def steady_state_error(t: Float[Array, " N"], err: Float[Array, " N"]) -> Float[Array, ""]:
    """RMS of err over t in [t1 - 2, t1] (= [8, 10] s for the default t1 = 10 s) [rad]."""
    window = t >= t[-1] - STEADY_WINDOW - 1e-9
    return jnp.sqrt(jnp.sum(jnp.where(window, err**2, 0.0)) / jnp.sum(window))


def peak_abs(u: Float[Array, "N n"]) -> Float[Array, " n"]:
    """max over time of |u_i|, per joint."""
    return jnp.max(jnp.abs(u), axis=0)


def summarize(traj, tol: float = TOL) -> dict:
    """The summary.json fields of one trajectory, as Python floats (inf settling time -> None
    in JSON, see `jsonable`). Per-joint values are lists in joint order."""
    t, z1 = traj.t, traj.z1
    err = tracking_error(z1)
    per_joint = jnp.abs(z1)
    return {
        "tol": tol,
        "settling_time": float(settling_time(t, err, tol)),
        "settling_time_per_joint": [float(settling_time(t, per_joint[:, i], tol)) for i in range(z1.shape[1])],
        "ise": float(ise(t, z1)),
        "ise_per_joint": [float(x) for x in ise_per_joint(t, z1)],
        "steady_state_error": float(steady_state_error(t, err)),
        "steady_state_error_per_joint": [
            float(steady_state_error(t, per_joint[:, i])) for i in range(z1.shape[1])
        ],
        "peak_abs_u": [float(x) for x in peak_abs(traj.u)],
    }
