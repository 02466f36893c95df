"""The two optimisers behind `--method`: Adam on forward-mode gradients, and CMA-ES (black box).

Both work in the same unconstrained theta of `tuning.params.Reparam` and on the same batch of
iteration k, and report per iteration the batch cost of the iterate they started from, so that
their history.csv files compare column for column (rollouts used, wall seconds, held-out cost).
"""

from typing import NamedTuple

import jax
import numpy as np
import optax

from .objective import CostWeights, batch_gradient, candidate_costs
from .params import Reparam

GRAD_CLIP = 10.0
"""Global-norm clip of the batch gradient before Adam: a guard against a spike that the robust
mean let through; measured batch gradients of the mean ISE have norm 0.5..5."""

CMA_PENALTY = 1e6
"""Cost CMA-ES is told for a candidate whose batch has a failed or non-finite rollout."""


class StepResult(NamedTuple):
    """One iteration: the new theta and optimiser state; train cost of the iterate before the
    update on this batch; gradient norm (None for CMA-ES); states dropped; rollouts used."""

    theta: np.ndarray
    opt_state: object
    train_cost: float
    grad_norm: float | None
    n_dropped: int
    rollouts: int


class Adam(NamedTuple):
    lr: float

    def optimizer(self) -> optax.GradientTransformation:
        return optax.chain(optax.clip_by_global_norm(GRAD_CLIP), optax.adam(self.lr))

    def init(self, theta: np.ndarray, seed: int):
        return jax.tree.map(np.asarray, self.optimizer().init(np.asarray(theta)))

    def step(self, theta, opt_state, reparam: Reparam, x0s, t1: float, weights: CostWeights) -> StepResult:
        bg = batch_gradient(theta, reparam, x0s, t1, weights)
        if np.isfinite(bg.cost):
            updates, opt_state = self.optimizer().update(bg.grad, opt_state, theta)
            theta = np.asarray(optax.apply_updates(np.asarray(theta), updates))
            opt_state = jax.tree.map(np.asarray, opt_state)  # host copies: picklable, device-free
        # Every state dropped: no information, so neither theta nor Adam's moments move.
        return StepResult(theta, opt_state, bg.cost, float(np.linalg.norm(bg.grad)), bg.n_dropped, len(x0s))


class CMAES(NamedTuple):
    """CMA-ES (the `cma` package) with step size sigma0 in theta (a log scale: 0.3 ~ 35 %)."""

    sigma0: float

    def init(self, theta: np.ndarray, seed: int):
        import cma

        es = cma.CMAEvolutionStrategy(np.asarray(theta), self.sigma0, {"seed": seed + 1, "verbose": -9})
        return {"es": es, "np_random": np.random.get_state()}

    def step(self, theta, opt_state, reparam: Reparam, x0s, t1: float, weights: CostWeights) -> StepResult:
        es = opt_state["es"]
        np.random.set_state(opt_state["np_random"])  # cma samples from NumPy's global generator
        candidates = np.asarray(es.ask())
        # The current mean is evaluated alongside, on the same batch, for the train-cost column.
        costs = candidate_costs(np.vstack([candidates, theta[None]]), reparam, x0s, t1, weights)
        told = np.where(np.isfinite(costs[:-1]), costs[:-1], CMA_PENALTY)
        es.tell(list(candidates), told.tolist())
        state = {"es": es, "np_random": np.random.get_state()}
        n_bad = int(np.sum(~np.isfinite(costs[:-1])))
        return StepResult(np.asarray(es.mean, np.float64), state, float(costs[-1]), None, n_bad, len(costs) * len(x0s))


def make_method(name: str, lr: float, sigma0: float):
    """Adam(lr) for 'adam', CMAES(sigma0) for 'cmaes' (which needs the optional `cma` package)."""
    if name == "adam":
        return Adam(lr)
    if name == "cmaes":
        try:
            import cma  # noqa: F401
        except ImportError:
            raise ValueError("--method cmaes needs the cma package: pip install -e .[bench]") from None
        return CMAES(sigma0)
    raise ValueError(f"unknown method {name!r}; choose adam or cmaes")
