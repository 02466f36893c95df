"""Would the gains run on a real arm? The deployment conditions, their targets, and the worst plant.

After tuning, the report scores the starting gains, the tuned gains and NSFTSMC on the held-out states
(nominal plant and held-out plants) under each digital condition of `CONDITIONS` (sfftac_jax/digital.py:
sampled controller, zero-order hold, Gaussian sensor noise, forward-Euler adaptive states), whatever the
run trained on, and checks the targets of `deployment_targets`.

`worst_plants` is the adversarial check: for the hardest held-out states, projected gradient ascent of the
row cost over the uncertainty box (every scale factor in [1 - S, 1 + S] and the payload in [lo, hi]),
started from the box's centre and from its heavy corner, on the loop the run trained on. The gradient is
forward mode (a handful of box coordinates), so the search costs a few rollouts per step.
"""

import functools
import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from sfftac_jax.digital import DigitalLoop
from sfftac_jax.montecarlo import split_loop, with_known_options
from sfftac_jax.uncertainty import PlantSpread, batch_of, box_size, scaled_plant

from . import heldout
from .objective import CostWeights, gradient_compiler_options, rollout_cost

CONDITIONS = {
    "1khz_noise_1e-3": DigitalLoop(rate=1000, noise_q=1e-3, noise_qd=0.1),
    "500hz_noise_1e-4": DigitalLoop(rate=500, noise_q=1e-4, noise_qd=1e-2),
}
"""The deployment conditions of the report: (sample rate, std of the noise on q [rad] and on qd [rad/s])."""

MAX_UNSETTLED_PER_64 = 1
"""On held-out plants, at most this many of every 64 held-out states may stay outside the band at t1."""
ISE_RATIO = 0.90
"""Mean ISE of the tuned gains over the starting gains', at most, under each condition."""
TV_RATIO_1KHZ = 1.5
"""Torque variation of the tuned gains over the starting gains', at most, at 1 kHz with the large noise."""


def evaluate_conditions(
    loop, sets: dict, t1: float, weights: CostWeights, noise_seed: int, u_max=30.0, known: dict | None = None,
) -> dict:
    """{condition: {set: heldout.statistics}} of `loop` (a controller with its parameters) for sets =
    {name: (x0s, plants)}; row i's noise keyed by fold_in(PRNGKey(noise_seed), i), the same rows and noise
    for every controller.

    known: {set: statistics} already computed on the same rows, noise seed, t1 and weights under the digital
    loop `weights.digital` (the tuner's held-out digital sets); a condition equal to that loop takes them
    instead of running the rollouts again (the same numbers: the digital loop's rows do not depend on how
    they are batched)."""
    out = {}
    for cond, digital in CONDITIONS.items():
        out[cond] = {}
        same = known is not None and weights.digital is not None and weights.digital.describe() == digital.describe()
        for name, batch in sets.items():
            if same and name in known:
                out[cond][name] = known[name]
                continue
            metrics = heldout.evaluate(loop, batch, t1, digital, noise_seed)
            out[cond][name] = heldout.statistics(metrics, weights, t1, u_max)
    return out


def deployment_targets(before: dict, after: dict) -> dict:
    """The deployment targets on {condition: {set: statistics}} of the starting and the tuned gains."""
    out = {}
    for cond in CONDITIONS:
        for name, a in after[cond].items():
            b = before[cond][name]
            key = f"{cond}_{name}"
            allowed = 0 if name == "nominal" else MAX_UNSETTLED_PER_64 * math.ceil(a["n"] / 64)
            out[f"{key}_settled"] = {"n_not_settled": a["n_not_settled"], "at_most": allowed,
                                     "before": b["n_not_settled"], "n": a["n"],
                                     "met": bool(a["n_not_settled"] <= allowed)}
            ratio = a["mean_ise"] / b["mean_ise"]
            out[f"{key}_mean_ise_ratio"] = {"ratio": ratio, "at_most": ISE_RATIO, "met": bool(ratio <= ISE_RATIO)}
            if cond.startswith("1khz"):
                out[f"{key}_steady_state_error_lower"] = {
                    "before": b["steady_state_error"], "after": a["steady_state_error"],
                    "met": bool(a["steady_state_error"] < b["steady_state_error"])}
                tv = a["torque_variation_mean"] / b["torque_variation_mean"]
                out[f"{key}_torque_variation_ratio"] = {"ratio": tv, "at_most": TV_RATIO_1KHZ,
                                                        "met": bool(tv <= TV_RATIO_1KHZ)}
    return out


class BoxCost(NamedTuple):
    """(J, dJ/dp) of one row at the plant p = (factors, payload) of the uncertainty box; hashable for jit."""

    t1: float
    weights: CostWeights

    def __call__(self, loop, nominal, x0, p, noise_id):
        def f(p):
            plant = scaled_plant(nominal, p[:-1], p[-1])
            J, ok = rollout_cost(loop, x0, plant, self.t1, self.weights, noise_id=noise_id)
            return J, (J, ok)

        grad, (J, ok) = jax.jacfwd(f, has_aux=True)(p)
        return J, grad, ok


def _box_cost(fn: BoxCost, loop, nominal, x0, p, noise_id):
    """fn(loop, nominal, x0, p, noise_id), compiled once per fn and loop structure, with the tuner's gradient
    options on CPUs (`objective.gradient_compiler_options`: the PUMA's digital loop takes XLA's older emitters)."""
    dynamic, static = eqx.partition((loop, nominal), eqx.is_array)
    options = gradient_compiler_options(loop, fn.weights) if jax.default_backend() == "cpu" else None
    return with_known_options(lambda key: _box_program(fn, static, key)(dynamic, x0, p, noise_id), options)


@functools.cache
def _box_program(fn: BoxCost, static, options: tuple):
    def run(dynamic, x0, p, noise_id):
        loop, nominal = eqx.combine(dynamic, static)
        return fn(loop, nominal, x0, p, noise_id)

    return jax.jit(run, compiler_options=dict(options) or None)


def worst_plants(
    loop, x0s: np.ndarray, costs: np.ndarray, nominal, spread: PlantSpread, t1: float,
    weights: CostWeights, n_states: int = 3, steps: int = 6, step_size: float = 0.25,
) -> list[dict]:
    """For the n_states rows of highest cost, the worst plant of the box that projected sign-gradient ascent
    of J finds (steps of step_size times the box's width, from the centre and from the heavy corner).

    Each entry: the row, its state, the worst factors and payload, J there and at the box's centre, and
    whether that rollout succeeded. The loop is `weights`' (continuous or digital, row noise id = its index).
    """
    m = box_size(nominal)
    s, (lo, hi) = spread.spread, spread.payload
    low = np.r_[np.full(m, 1.0 - s), lo]
    high = np.r_[np.full(m, 1.0 + s), hi]
    width = high - low
    fn = BoxCost(float(t1), weights)
    g = eqx.combine(*split_loop(loop))  # filter_jit traces the arrays (the parameters) and bakes in the rest
    order = np.argsort(-np.where(np.isfinite(costs), costs, np.inf), kind="stable")[:n_states]
    results = []
    for row in order:
        x0 = jnp.asarray(x0s[row])
        best = None
        centre = None
        for start in (0.5 * (low + high), high):
            p = start.copy()
            for k in range(steps + 1):
                J, grad, ok = _box_cost(fn, g, nominal, x0, jnp.asarray(p), float(row))
                J, grad, ok = float(J), np.asarray(grad), bool(ok)
                if centre is None:
                    centre = J
                score = J if ok and math.isfinite(J) else math.inf
                if best is None or score > best["cost"]:
                    best = {"cost": score, "p": p.copy(), "success": ok}
                if k == steps or not np.all(np.isfinite(grad)):
                    break
                p = np.clip(p + step_size * width * np.sign(grad), low, high)
        results.append({
            "row": int(row), "x0": [float(v) for v in x0s[row]], "heldout_cost": float(costs[row]),
            "worst_factors": [float(v) for v in best["p"][:-1]], "worst_payload": float(best["p"][-1]),
            "worst_cost": best["cost"], "centre_cost": centre, "worst_success": best["success"],
        })
    return results


def settle_on(loop, case: dict, nominal, t1: float, digital, noise_seed: int, lanes=None) -> dict:
    """Settling time, ISE and success of one worst_plants entry under `loop` (the held-out evaluation's)."""
    plant = scaled_plant(nominal, np.asarray(case["worst_factors"]), case["worst_payload"])
    plants = batch_of(jax.tree.map(np.asarray, plant), 1)
    m = heldout.evaluate(loop, (np.asarray([case["x0"]]), plants), t1, digital, noise_seed,
                         noise_ids=[case["row"]], lanes=lanes)
    settle = float(m["settle_time"][0])
    return {"settle_time": settle if math.isfinite(settle) else None, "ise": float(m["ise"][0]),
            "success": bool(m["success"][0])}
