"""The tuning cost of one rollout, its forward-mode gradient, and the robust mean over a batch.

Cost of one rollout from x0 over [0, T] (saved grid every 0.01 s, trapezoidal rule):

    J = ISE + w_time * ITAE + w_band * band + w_effort * effort + w_chatter * chatter + w_tv * tv
    ISE     = int ||z1||^2 dt                                   [rad^2 s]   (sfftac_jax.metrics.ise)
    ITAE    = int t err(t) dt,  err = max_i |z1_i|             [rad s^2]   late error weighs more
    band    = int err^2 / (err^2 + tol^2) dt,  tol = 0.01 rad  [s]         soft time outside the band
    effort  = int ||u / u_max||^2 dt / n                        [s]
    chatter = sum_k ||u(t_k+1) - u(t_k)||^2 / (n u_max^2)       [-]        torque chattering
    tv      = sum_k |u_k - u_(k-1)|_1 / (t1 n u_max)            [1/s]      the digital loop's torque
                                                                           variation per second, normalised

ISE alone is blind to the small errors that decide the settling time and the steady-state error
(an error of 0.005 rad adds 2.5e-5 rad^2 per second to an ISE of 1..15): `band` is a smooth count
of the seconds spent outside the settling tolerance, so its gradient pulls the error into the band
sooner and deeper (an error of tol / 4 still costs 0.06 per second).

With `CostWeights.digital` set, every rollout is the sampled controller of `sfftac_jax.digital`, each
row with its own sensor noise, keyed by its noise id (common random numbers: the same rows see the
same noise at every iterate); with `CostWeights.continuous_fraction` f > 0 as well, that fraction of the
rows (spread evenly over the batch, `continuous_rows`) runs on the continuous loop with exact
measurements instead, so that one objective sees the digital loop's noise and the continuous loop's
settling.

The batch cost is mean(J) + w_tail * CVaR_a(J) over the rows whose gradient is kept (`robust_mean`):
CVaR_a is the mean of the worst ceil(a B) of the B rows, the tail that a mean alone neglects. With a
torque-variation cap (`CostWeights.tv_cap` > 0) it adds the hinge w_tv_cap * max(0, mean(tv) / tv_cap - 1)^2
on the mean tv of the batch's digital rows: a constraint, free below the cap, where the linear w_tv * tv
charges every reduction of the chattering against the tracking (docs/tuning.md).
Gradients are forward-mode sensitivities (`jax.jacfwd` through diffrax.ForwardMode) of the
Tsit5 solve at rtol = atol = 1e-9: with 13 parameters they took 1.25x the wall time of reverse
mode (RecursiveCheckpointAdjoint) on a measured batch but compiled in half the time (23 s against
41 s), need no checkpointing memory, and give one gradient per state, which the robust mean
needs. See docs/tuning.md for why this solver and the varpi2 floor.
"""

import math
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from sfftac_jax.closed_loop import ClosedLoop
from sfftac_jax.digital import DigitalLoop, row_key, simulate_digital
from sfftac_jax.metrics import TOL, ise, tracking_error
from sfftac_jax.montecarlo import CPU_COMPILER_OPTIONS, digital_lanes, map_states, split_loop
from sfftac_jax.plant import AbstractManipulator
from sfftac_jax.simulate import SolverConfig, save_grid, simulate

from .params import Reparam

TRAIN_SOLVER = SolverConfig(
    solver=diffrax.Tsit5(), rtol=1e-9, atol=1e-9, dt=1e-4, max_steps=200_000, adjoint=diffrax.ForwardMode()
)
"""The training solve, forward-mode differentiable. With varpi2 = 0.03, rtol = atol = 1e-8 still
let the sensitivities of 2 (paper gains) and 5 (stiffer gains) of 16 random states explode over
3 s; 1e-9 let none, at 1.3x the wall time (docs/tuning.md)."""

MAX_RELATIVE_SENSITIVITY = 100.0
"""A state's gradient is dropped when ||dJ/dtheta|| / J exceeds this. theta is a log scale, so
this is the % change of J per % change of a gain: finite differences of converged solves gave
0.1..3 on the measured panel, exploded gradients 1e29 and more."""


class CostWeights(NamedTuple):
    """Weights of the optional terms of J (ISE always has weight 1), of the batch's tail, and the loop J
    is measured on: `digital` None for the continuous loop, else the sampled controller with noise keyed
    by fold_in(PRNGKey(noise_seed), row's noise id)."""

    time: float = 0.1
    band: float = 1.0
    effort: float = 0.0
    chatter: float = 0.0
    tv: float = 0.0
    tail: float = 0.0
    tail_level: float = 0.25
    digital: DigitalLoop | None = None
    noise_seed: int = 0
    continuous_fraction: float = 0.0
    tv_cap: float = 0.0  # the cap on the mean normalised tv of a batch's digital rows [1/s]; 0: none
    w_tv_cap: float = 0.0  # the weight of its hinge

    @property
    def capped(self) -> bool:
        """Whether the torque-variation hinge is on (a digital loop, a cap and a weight)."""
        return self.digital is not None and self.tv_cap > 0 and self.w_tv_cap > 0


def tv_cap_penalty(mean_tv: float, weights: CostWeights) -> tuple[float, float]:
    """(w_tv_cap * max(0, mean_tv / tv_cap - 1)^2, its derivative in mean_tv); (0, 0) when the cap is off."""
    if not weights.capped:
        return 0.0, 0.0
    if not np.isfinite(mean_tv):
        return np.inf, 0.0
    excess = max(0.0, mean_tv / weights.tv_cap - 1.0)
    return weights.w_tv_cap * excess**2, 2.0 * weights.w_tv_cap * excess / weights.tv_cap


def continuous_rows(b: int, fraction: float) -> np.ndarray:
    """Which of b rows a mixed batch runs on the continuous loop: floor(fraction * b) of them, spread evenly
    (row i when floor((i + 1) f) > floor(i f))."""
    i = np.arange(b)
    return np.floor((i + 1) * fraction + 1e-9) > np.floor(i * fraction + 1e-9)


def row_parts(n_rows: int, weights: CostWeights, b: int | None = None) -> list[tuple[CostWeights, np.ndarray]]:
    """[(the weights a part of the rows is costed with, the part's row indices)]: one part, or the digital
    and the continuous rows of a mixed batch (`CostWeights.continuous_fraction`); row r is row r mod b of a
    batch of b rows (b: n_rows unless the rows tile a batch, as candidate_costs's do)."""
    if weights.digital is None or weights.continuous_fraction <= 0:
        return [(weights, np.arange(n_rows))]
    b = n_rows if b is None else b
    mask = continuous_rows(b, weights.continuous_fraction)[np.arange(n_rows) % b]
    digital = weights._replace(continuous_fraction=0.0)  # a part is one loop: the weights of a batch of it
    parts = [(digital, np.flatnonzero(~mask)), (digital._replace(digital=None), np.flatnonzero(mask))]
    return [(w, idx) for w, idx in parts if idx.size]


def part_lanes(weights: CostWeights, n_rows: int) -> int | None:
    """Rows of a part vmapped together on each device (map_states' lanes). The rows of a digital part all run
    the same fixed sample grid, so one vmap over a device's share loses nothing to lockstep, and it amortises
    XLA's per-operation cost over the lanes (measured on the default run's 14 rows: the value and gradient
    2.2x faster than one row at a time). A continuous part's adaptive solves differ in length: one at a time."""
    share = -(-n_rows // len(jax.devices()))
    if weights.digital is None or share <= 1:
        return None
    return digital_lanes(share)


def digital_rows(n_rows: int, weights: CostWeights, b: int | None = None) -> np.ndarray:
    """(n_rows,) bool: the rows that run on the digital loop (those the torque-variation cap averages)."""
    mask = np.zeros(n_rows, bool)
    for w, idx in row_parts(n_rows, weights, b):
        mask[idx] = w.digital is not None
    return mask


def gradient_compiler_options(loop: ClosedLoop, weights: CostWeights) -> dict:
    """XLA options for the forward-mode gradient program of `loop` on the loop of `weights` (one part of a
    batch), on CPUs. The digital loop of an arm without closed-form dynamics (the PUMA 560: ~3000 scalar
    operations per vector-field call, each carrying 13 tangents) gets XLA's older emitters
    (montecarlo.CPU_COMPILER_OPTIONS): one PUMA tuner step's value and gradient (6 rows, 2 s, 1 kHz with noise)
    took 3.95 s with them against 35.1 s without, at the same compile time (benchmarks/RESULTS.md section 7).
    XLA's defaults elsewhere: the PUMA's continuous loop 22.3 s against 24.7 s with them, the two-link arm's
    digital gradient 1.38x slower with them."""
    return dict(CPU_COMPILER_OPTIONS) if weights.digital is not None and not loop.plant.closed_form else {}


def _map_parts(make, args, rows: tuple, weights: CostWeights, b: int | None = None, options=lambda w: None) -> dict:
    """map_states of make(weights of the part) over each part of `rows` (row_parts), reassembled in row order;
    options(weights of the part): map_states' compiler_options."""
    n_rows = len(rows[0])
    parts = row_parts(n_rows, weights, b)
    if len(parts) == 1:
        w = parts[0][0]
        return map_states(make(w), args, rows, part_lanes(w, n_rows), options(w))
    out = {}
    for w, idx in parts:
        part = map_states(make(w), args, jax.tree.map(lambda a, idx=idx: np.asarray(a)[idx], rows),
                          part_lanes(w, idx.size), options(w))
        for key, value in part.items():
            value = np.asarray(value)
            if key not in out:
                out[key] = np.zeros((n_rows, *value.shape[1:]), value.dtype)
            out[key][idx] = value
    return out


def band_integrand(err, tol: float = TOL):
    """err^2 / (err^2 + tol^2): ~1 outside the settling band, ~(err / tol)^2 inside (jnp or NumPy)."""
    return err**2 / (err**2 + tol**2)


def cost_terms(
    t: Float[Array, " N"], z1: Float[Array, "N n"], u: Float[Array, "N n"], u_max, tv=0.0
) -> dict[str, Array]:
    """The six terms of J on a saved trajectory; tv the digital loop's torque variation per second [N m / s]."""
    n = z1.shape[-1]
    un = u / u_max
    err = tracking_error(z1)
    return {
        "tv": tv / (n * jnp.mean(jnp.asarray(u_max))),
        "ise": ise(t, z1),
        "itae": jnp.trapezoid(t * err, t),
        "band": jnp.trapezoid(band_integrand(err), t),
        "effort": jnp.trapezoid(jnp.sum(un**2, axis=-1), t) / n,
        "chatter": jnp.sum(jnp.diff(un, axis=0) ** 2) / n,
    }


def combine(terms: dict, weights: CostWeights):
    """J from its terms (works on jnp and NumPy values)."""
    return (
        terms["ise"]
        + weights.time * terms["itae"]
        + weights.band * terms["band"]
        + weights.effort * terms["effort"]
        + weights.chatter * terms["chatter"]
        + weights.tv * terms["tv"]
    )


def tail_mean(values: np.ndarray, level: float) -> tuple[float, np.ndarray]:
    """(CVaR_level, the indices it averages): the mean of the worst ceil(level * B) of B values."""
    values = np.asarray(values, np.float64)
    k = max(1, math.ceil(level * values.size))
    worst = np.argsort(-values, kind="stable")[:k]
    return float(values[worst].mean()), worst


def rollout_terms(
    loop: ClosedLoop, x0, plant: AbstractManipulator, t1: float, weights: CostWeights,
    solver: SolverConfig = TRAIN_SOLVER, noise_id=0, plant_jacobian: bool = False,
):
    """(cost_terms, success) of one rollout of `loop` (a robot's loop under the controller being tuned,
    disturbance and saturation on) around the true plant `plant` (the controller keeps the robot's nominal
    model); on the digital loop of `weights.digital` with the noise of `noise_id` if it is set (plant_jacobian:
    `simulate_digital`'s, for forward-mode gradients)."""
    loop = loop.with_plant(plant)
    if weights.digital is None:
        traj, tv = simulate(loop, x0, t1, solver=solver), 0.0
    else:
        traj, tv = simulate_digital(loop, x0, t1, weights.digital, row_key(weights.noise_seed, noise_id),
                                    plant_jacobian=plant_jacobian)
    return cost_terms(traj.t, traj.z1, traj.u, loop.controller.u_max, tv), traj.success


def rollout_cost(
    loop: ClosedLoop, x0, plant: AbstractManipulator, t1: float, weights: CostWeights,
    solver: SolverConfig = TRAIN_SOLVER, noise_id=0,
):
    """(J, success) of one rollout (see `rollout_terms`)."""
    terms, success = rollout_terms(loop, x0, plant, t1, weights, solver, noise_id)
    return combine(terms, weights), success


class StateGradient(NamedTuple):
    """J and dJ/dtheta of one (state, plant) row through the tuner's solve; hashable, so its compile is cached.
    Its args are (theta, reparam, the loop's traced half): the loop is data, so one compile serves every iterate."""

    t1: float
    weights: CostWeights
    solver: SolverConfig = TRAIN_SOLVER
    static: object = None  # the loop's static half (sfftac_jax.montecarlo.split_loop)
    plant_jacobian: bool | None = None  # tangents through the digital plant's Jacobian; None: when P > 3n

    def __call__(self, args, row):
        theta, reparam, dynamic = args
        loop = eqx.combine(dynamic, self.static)
        x0, plant, *rest = row  # (x0, plant) or (x0, plant, noise id)
        noise_id = rest[0] if rest else 0
        # One tangent per gain: through the digital plant's Jacobian (3n directions) when there are more gains.
        via_jacobian = jnp.size(theta) > 3 * loop.n if self.plant_jacobian is None else self.plant_jacobian

        if self.weights.capped:  # J and tv, and both gradients (the same tangents)
            def f(th):
                terms, ok = rollout_terms(reparam.apply(th, loop), x0, plant, self.t1, self.weights, self.solver,
                                          noise_id, via_jacobian)
                out = jnp.stack([combine(terms, self.weights), terms["tv"]])
                return out, (out, ok)

            jac, (out, ok) = jax.jacfwd(f, has_aux=True)(theta)
            return {"cost": out[0], "grad": jac[0], "tv": out[1], "tv_grad": jac[1], "success": ok}

        def f(th):
            terms, ok = rollout_terms(reparam.apply(th, loop), x0, plant, self.t1, self.weights, self.solver,
                                      noise_id, via_jacobian)
            J = combine(terms, self.weights)
            return J, (J, ok)

        grad, (J, ok) = jax.jacfwd(f, has_aux=True)(theta)
        return {"cost": J, "grad": grad, "success": ok}


class CandidateCost(NamedTuple):
    """J of one (candidate, state, plant, noise id) row (theta (P), x0 (2n), plant, ()), without gradients (CMA-ES).

    Pairs rather than a vmap over candidates: a vmapped solve runs in lockstep until its stiffest
    lane is done, and CMA-ES samples stiff gains (one measured generation took 2 min that way).
    """

    t1: float
    weights: CostWeights
    solver: SolverConfig = TRAIN_SOLVER
    static: object = None

    def __call__(self, args, row):
        reparam, dynamic = args
        loop = eqx.combine(dynamic, self.static)
        theta, x0, plant, *rest = row
        noise_id = rest[0] if rest else 0
        terms, ok = rollout_terms(reparam.apply(theta, loop), x0, plant, self.t1, self.weights, self.solver, noise_id)
        return {"cost": combine(terms, self.weights), "tv": terms["tv"], "success": ok}


class BatchGradient(NamedTuple):
    """The robust mean of one batch: cost, gradient (P,), how many states were dropped."""

    cost: float
    grad: np.ndarray
    n_dropped: int
    per_state_cost: np.ndarray


def robust_mean(
    cost: np.ndarray, grad: np.ndarray, success: np.ndarray, tail: float = 0.0, tail_level: float = 0.25,
    cap: tuple | None = None,
) -> BatchGradient:
    """Cost mean(J) + tail * CVaR_tail_level(J) and its gradient over the states whose rollout succeeded and
    whose gradient is finite with relative sensitivity <= MAX_RELATIVE_SENSITIVITY; zero gradient and inf
    cost if none. cap = (weights, tv (B,), tv_grad (B, P), digital rows (B,) bool) adds the torque-variation
    hinge (`tv_cap_penalty`) on the mean tv of the kept digital rows."""
    cost, grad = np.asarray(cost, np.float64), np.asarray(grad, np.float64)
    finite = np.isfinite(cost) & np.all(np.isfinite(grad), axis=1) & np.asarray(success, bool)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        rel = np.linalg.norm(np.where(finite[:, None], grad, 0.0), axis=1) / np.abs(np.where(finite, cost, 1.0))
    keep = finite & (rel <= MAX_RELATIVE_SENSITIVITY)
    if not keep.any():
        return BatchGradient(np.inf, np.zeros(grad.shape[1]), int(cost.size), cost)
    kept_cost, kept_grad = cost[keep], grad[keep]
    total, total_grad = float(kept_cost.mean()), kept_grad.mean(axis=0)
    if tail > 0:
        cvar, worst = tail_mean(kept_cost, tail_level)
        total, total_grad = total + tail * cvar, total_grad + tail * kept_grad[worst].mean(axis=0)
    if cap is not None and cap[0].capped:
        weights, tv, tv_grad, digital = cap
        rows = keep & np.asarray(digital, bool)
        if rows.any():
            value, slope = tv_cap_penalty(float(np.mean(np.asarray(tv)[rows])), weights)
            total, total_grad = total + value, total_grad + slope * np.asarray(tv_grad, np.float64)[rows].mean(axis=0)
    return BatchGradient(total, total_grad, int((~keep).sum()), cost)


def batch_gradient(theta, reparam: Reparam, batch: tuple, t1: float, weights: CostWeights, loop: ClosedLoop
                   ) -> BatchGradient:
    """Per-row forward-mode gradients over batch = (x0s (B, 2n), plants with leading axis B, noise ids (B,)),
    sharded over every device, robustly averaged (with the tail term of `weights`)."""
    save_grid(t1)
    dynamic, static = split_loop(loop)
    out = _map_parts(lambda w: StateGradient(t1, w, static=static), (jnp.asarray(theta), reparam, dynamic),
                     tuple(batch), weights, options=lambda w: gradient_compiler_options(loop, w))
    cap = None
    if weights.capped:  # a continuous part has no tv: zeros, masked out
        n_rows, n_p = len(batch[0]), np.size(theta)
        tv = out.get("tv", np.zeros(n_rows))
        tv_grad = out.get("tv_grad", np.zeros((n_rows, n_p)))
        cap = (weights, tv, tv_grad, digital_rows(n_rows, weights))
    return robust_mean(out["cost"], out["grad"], out["success"], weights.tail, weights.tail_level, cap)


def candidate_costs(thetas, reparam: Reparam, batch: tuple, t1: float, weights: CostWeights, loop: ClosedLoop
                    ) -> np.ndarray:
    """mean(J) + tail * CVaR(J) over the batch's (state, plant, noise id) rows for each candidate theta (K, P)
    -> (K,); inf where any rollout failed."""
    save_grid(t1)
    thetas = np.asarray(thetas, np.float64)
    k, b = len(thetas), len(batch[0])

    def tile(a):  # candidate-major: every candidate meets the whole batch
        return np.tile(np.asarray(a, np.float64), (k,) + (1,) * (np.ndim(a) - 1))

    rows = (np.repeat(thetas, b, axis=0), *jax.tree.map(tile, tuple(batch)))
    dynamic, static = split_loop(loop)
    out = _map_parts(lambda w: CandidateCost(t1, w, static=static), (reparam, dynamic), rows, weights, b)
    cost = np.where(out["success"], out["cost"], np.inf).reshape(k, b)
    total = np.mean(cost, axis=1)
    if weights.tail > 0:
        total = total + weights.tail * np.array([tail_mean(c, weights.tail_level)[0] for c in cost])
    if weights.capped:
        digital = digital_rows(b, weights)
        tv = np.asarray(out["tv"], np.float64).reshape(k, b)[:, digital]
        total = total + np.array([tv_cap_penalty(float(np.mean(row)), weights)[0] for row in tv])
    return total
