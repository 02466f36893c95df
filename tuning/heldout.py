"""The held-out set: its own initial states, evaluated with the ACCURATE solve over the full horizon.

The held-out cost, used for best-so-far, is the tracking part of the training cost on this set:
mean over states of ISE + w_time * ITAE + w_band * band (docs/tuning.md). The effort and chatter terms are
training regularisers only (`sfftac_jax.batch.rollout_metrics` returns peak |u|, which the report
shows, but not u(t)).
"""

import math
from typing import NamedTuple

import jax
import numpy as np

from sfftac_jax.batch import rollout_metrics
from sfftac_jax.gains import SFFTACGains, as_arrays
from sfftac_jax.metrics import TOL
from sfftac_jax.montecarlo import percentile_inf
from sfftac_jax.robots import get_robot
from sfftac_jax.simulate import ACCURATE

from .objective import CostWeights, band_integrand
from .sharding import map_states

ARM_LANES = 8
"""Held-out rollouts vmapped together per device for a robot other than the two-link arm."""
HELDOUT_T1 = 10.0
"""Held-out horizon [s]: docs/metrics.md's, so that the steady-state error is the RMS over [8, 10] s."""


class HeldOutRollout(NamedTuple):
    """`rollout_metrics` of one (state, plant) row for `controller` ("sfftac" | "nsftsmc"); hashable for the cache."""

    controller: str
    t1: float
    robot: str = "two-link"

    def __call__(self, gains, row):
        x0, plant = row
        loop = get_robot(self.robot).closed_loop(self.controller, gains).with_plant(plant)
        return rollout_metrics(loop, x0, self.t1, solver=ACCURATE, tol=TOL)


def initial_states(key, n: int, robot: str = "two-link") -> np.ndarray:
    """n rows [q, qd] from `robot`'s Monte-Carlo default distribution (montecarlo's)."""
    return get_robot(robot).sample_states(key, n)


def heldout_states(seed: int, n: int, robot: str = "two-link") -> np.ndarray:
    """n rows [q, qd] from the Monte-Carlo default distribution, key PRNGKey(seed)."""
    return initial_states(jax.random.PRNGKey(seed), n, robot)


def evaluate(
    gains: SFFTACGains, batch: tuple, t1: float = HELDOUT_T1, controller: str = "sfftac", robot: str = "two-link"
) -> dict:
    """Per-row metrics (see rollout_metrics) of every held-out (state, plant) row of batch = (x0s,
    plants), host arrays with leading axis N."""
    # An n-joint arm's vector field is library code of many small ops: one state at a time costs 5x per
    # state what 8 vmapped states do (benchmarks/robots.py). The two-link arm keeps one at a time.
    lanes = None if get_robot(robot).is_paper_arm else ARM_LANES
    return map_states(HeldOutRollout(controller, float(t1), robot), as_arrays(gains), batch, lanes=lanes)


def heldout_cost(metrics: dict, weights: CostWeights, t1: float = HELDOUT_T1) -> float:
    """Mean of ISE + w_time * ITAE + w_band * band over the set; inf if any rollout failed or is non-finite."""
    err = metrics["err"]
    t = np.linspace(0.0, t1, err.shape[1])
    itae = np.trapezoid(t * err, t, axis=1)
    band = np.trapezoid(band_integrand(err), t, axis=1)
    per_state = metrics["ise"] + weights.time * itae + weights.band * band
    if not (np.all(metrics["success"]) and np.all(np.isfinite(per_state))):
        return math.inf
    return float(np.mean(per_state))


def statistics(metrics: dict, weights: CostWeights, t1: float = HELDOUT_T1) -> dict:
    """The report's numbers for one controller on the held-out set (means over states).

    settle_time_p50/p95: percentiles over all states at tol 0.01 rad, never settled = +inf (null
    in JSON); steady_state_error: mean over states of the RMS of err over [t1 - 2, t1];
    peak_abs_u: max over states and time, per joint [N m].
    """
    settle = np.asarray(metrics["settle_time"], np.float64)
    settle = np.where(np.isnan(settle), np.inf, settle)
    return {
        "heldout_cost": heldout_cost(metrics, weights, t1),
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
