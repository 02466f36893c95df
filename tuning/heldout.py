"""The held-out set: its own initial states, evaluated with the ACCURATE solve over the full horizon.

The held-out cost, used for best-so-far, is the tracking part of the training cost on this set:
mean over states of ISE + w_time * ITAE + w_band * band (docs/tuning.md). The effort and chatter terms are
training regularisers only (`sfftac_jax.batch.rollout_metrics` returns peak |u|, which the report
shows, but not u(t)).
"""

import math
from typing import NamedTuple

import equinox as eqx
import jax
import numpy as np

from sfftac_jax.batch import rollout_metrics
from sfftac_jax.closed_loop import ClosedLoop
from sfftac_jax.digital import DigitalLoop, digital_rollout_metrics, row_key
from sfftac_jax.metrics import TOL
from sfftac_jax.montecarlo import DIGITAL_LANES, map_states, percentile_inf, split_loop
from sfftac_jax.robots import get_robot
from sfftac_jax.simulate import ACCURATE

from .objective import CostWeights, band_integrand, tail_mean, tv_cap_penalty

ARM_LANES = 8
"""Held-out rollouts vmapped together per device for a robot whose rollouts gain from it (Robot.vmapped_rollouts)."""
HELDOUT_T1 = 10.0
"""Held-out horizon [s]: docs/metrics.md's, so that the steady-state error is the RMS over [8, 10] s."""


class HeldOutRollout(NamedTuple):
    """`rollout_metrics` of one (state, plant, noise id) row of the loop given as data (args = (the loop's
    traced half, noise_seed)), on the continuous loop (ACCURATE) or on `digital` with the noise of
    fold_in(PRNGKey(noise_seed), noise id); hashable for the cache. The seed is data, not a field, so that sets
    of other seeds (the test set's, the deployment check's) share one compile: a PUMA 560 program takes 20-30 s."""

    t1: float
    digital: DigitalLoop | None = None
    static: object = None  # the loop's static half (sfftac_jax.montecarlo.split_loop)

    def __call__(self, args, row):
        dynamic, noise_seed = args
        x0, plant, noise_id = row
        loop = eqx.combine(dynamic, self.static).with_plant(plant)
        if self.digital is None:
            return rollout_metrics(loop, x0, self.t1, solver=ACCURATE, tol=TOL)
        return digital_rollout_metrics(loop, x0, self.t1, self.digital, row_key(noise_seed, noise_id), TOL)


def initial_states(key, n: int, robot: str = "two-link") -> np.ndarray:
    """n rows [q, qd] from `robot`'s Monte-Carlo default distribution (montecarlo's)."""
    return get_robot(robot).sample_states(key, n)


def heldout_states(seed: int, n: int, robot: str = "two-link") -> np.ndarray:
    """n rows [q, qd] from the Monte-Carlo default distribution, key PRNGKey(seed)."""
    return initial_states(jax.random.PRNGKey(seed), n, robot)


def robot_lanes(robot: str) -> int | None:
    """Held-out rollouts of `robot` vmapped together per device on the continuous loop."""
    # An n-joint arm's vector field is library code of many small ops: one state at a time costs 5x per
    # state what 8 vmapped states do (benchmarks/robots.py). The two-link arm keeps one at a time.
    return ARM_LANES if get_robot(robot).vmapped_rollouts else None


def evaluate(
    loop: ClosedLoop, batch: tuple, t1: float = HELDOUT_T1, digital: DigitalLoop | None = None, noise_seed: int = 0,
    noise_ids=None, lanes: int | None = None,
) -> dict:
    """Per-row metrics (see rollout_metrics) of `loop` (a robot's loop under a controller with its parameters)
    on every held-out (state, plant) row of batch = (x0s, plants), host arrays with leading axis N; on
    `digital`, row i's noise is fold_in(PRNGKey(noise_seed), id_i), id_i = noise_ids[i] (default i), and the
    metrics add torque_variation. lanes: see `robot_lanes`; the digital loop's fixed grid costs the same for
    every row (no lane waits for another), so it always vmaps DIGITAL_LANES."""
    if digital is not None:
        lanes = DIGITAL_LANES
    x0s, plants = batch
    ids = np.arange(len(x0s)) if noise_ids is None else noise_ids
    rows = (x0s, plants, np.asarray(ids, dtype=np.float64))
    pad_to = lane_groups(len(x0s), lanes) if digital is None and lanes is not None else None
    dynamic, static = split_loop(loop)
    fn = HeldOutRollout(float(t1), digital, static)
    return map_states(fn, (dynamic, np.asarray(noise_seed, np.int64)), rows, lanes=lanes, pad_to=pad_to)


def lane_groups(n: int, lanes: int) -> int:
    """n rows padded to whole groups of `lanes` on every device: the rows a vmapped continuous evaluation runs.

    Why: sets of other sizes then share one compiled program (the nominal set's 12 states and two paper cases,
    the uncertain set's 12 states: 7 and 6 rows a device, 8 both), and a PUMA 560 program takes 12-17 s to
    compile. The padding costs little, since a device's vmapped lanes run in lockstep until the slowest is done.
    """
    n_dev = min(len(jax.devices()), n)
    return n_dev * lanes * math.ceil(n / (n_dev * lanes))


def row_costs(metrics: dict, weights: CostWeights, t1: float = HELDOUT_T1, u_max=None) -> np.ndarray:
    """ISE + w_time * ITAE + w_band * band (+ w_tv * tv on the digital loop, u_max the actuator limit) per row."""
    err = metrics["err"]
    t = np.linspace(0.0, t1, err.shape[1])
    itae = np.trapezoid(t * err, t, axis=1)
    band = np.trapezoid(band_integrand(err), t, axis=1)
    per_state = metrics["ise"] + weights.time * itae + weights.band * band
    if "torque_variation" in metrics and weights.tv > 0:
        per_state = per_state + weights.tv * normalised_tv(metrics, u_max)
    return per_state


def normalised_tv(metrics: dict, u_max=30.0) -> np.ndarray:
    """Each row's torque variation as the cost's tv term, sum |du|_1 / (t1 n u_max) [1/s]."""
    n = np.shape(metrics["max_abs_u"])[1]
    return np.asarray(metrics["torque_variation"], np.float64) / (n * float(np.mean(u_max)))


def mean_tv(metrics: dict, u_max=30.0) -> float:
    """The set's mean normalised torque variation (`normalised_tv`) [1/s]."""
    return float(np.mean(normalised_tv(metrics, u_max)))


def heldout_cost(metrics: dict, weights: CostWeights, t1: float = HELDOUT_T1, u_max=30.0) -> float:
    """mean + w_tail * CVaR of the row costs (`row_costs`) over the set (+ the torque-variation hinge on a
    digital set, when `weights` has a cap); inf if any rollout failed or is non-finite."""
    per_state = row_costs(metrics, weights, t1, u_max)
    if not (np.all(metrics["success"]) and np.all(np.isfinite(per_state))):
        return math.inf
    total = float(np.mean(per_state))
    if weights.tail > 0:
        total += weights.tail * tail_mean(per_state, weights.tail_level)[0]
    if weights.capped and "torque_variation" in metrics:
        total += tv_cap_penalty(mean_tv(metrics, u_max), weights)[0]
    return total


def statistics(metrics: dict, weights: CostWeights, t1: float = HELDOUT_T1, u_max=30.0) -> dict:
    """The report's numbers for one controller on the held-out set (means over states).

    settle_time_p50/p95: percentiles over all states at tol 0.01 rad, never settled = +inf (null
    in JSON); settle_time_max: the worst row; steady_state_error: mean over states of the RMS of err
    over [t1 - 2, t1]; peak_abs_u: max over states and time, per joint [N m]; worst_row: the row of
    the highest cost (`row_costs`) with its numbers; torque_variation_mean (digital sets only) [N m / s].
    """
    settle = np.asarray(metrics["settle_time"], np.float64)
    settle = np.where(np.isnan(settle), np.inf, settle)
    per_row = row_costs(metrics, weights, t1, u_max)
    worst = int(np.argmax(np.where(np.isfinite(per_row), per_row, np.inf)))
    extra = {}
    if "torque_variation" in metrics:
        extra["torque_variation_mean"] = float(np.mean(metrics["torque_variation"]))
    return {
        **extra,
        "settle_time_max": float(np.max(settle)),
        "worst_row": {"index": worst, "cost": float(per_row[worst]), "ise": float(metrics["ise"][worst]),
                      "settle_time": float(settle[worst]),
                      "steady_state_error": float(metrics["steady_state_error"][worst])},
        "heldout_cost": heldout_cost(metrics, weights, t1, u_max),
        "mean_ise": float(np.mean(metrics["ise"])),
        "settle_time_p50": percentile_inf(settle, 50.0),
        "settle_time_p95": percentile_inf(settle, 95.0),
        "n_not_settled": int(np.sum(~np.isfinite(settle))),
        "steady_state_error": float(np.mean(metrics["steady_state_error"])),
        "peak_abs_u": [float(x) for x in np.max(metrics["max_abs_u"], axis=0)],
        "n_failed": int(np.sum(~np.asarray(metrics["success"], bool))),
        "n": int(settle.size),
    }


def with_paper_cases(x0s: np.ndarray, robot: str = "two-link") -> np.ndarray:
    """The held-out rows followed by the cases 1 and 2 (two-link: the paper's): one compiled evaluation
    serves both the held-out statistics and the before/after tracking-error figure."""
    return np.concatenate([x0s, get_robot(robot).case_states()])


def split_paper_cases(metrics: dict, robot: str = "two-link") -> tuple[dict, dict]:
    """(held-out metrics, {case: err(t) (N,)}) from an evaluation of `with_paper_cases` rows."""
    names = sorted(get_robot(robot).cases)
    k = len(names)
    heldout = {key: v[:-k] for key, v in metrics.items()}
    return heldout, {c: metrics["err"][-k + i] for i, c in enumerate(names)}
