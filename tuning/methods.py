"""The optimisers behind `--method`: Adam on forward-mode gradients, CMA-ES and random search (black box).

All work in the same unconstrained theta of `tuning.params.Reparam`, on the same batch of (state,
plant) rows of iteration k, keep every iterate inside the certificate T_max <= --max-t-max
(`tuning.certificate`), and report per iteration the batch cost of the iterate they started from,
so that their history.csv files compare column for column (rollouts used, wall seconds, held-out cost).
"""

from typing import NamedTuple

import jax
import numpy as np
import optax

from .certificate import Certificate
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
    certificate: Certificate

    def optimizer(self) -> optax.GradientTransformation:
        return optax.chain(optax.clip_by_global_norm(GRAD_CLIP), optax.adam(self.lr))

    def init(self, theta: np.ndarray, seed: int):
        return jax.tree.map(np.asarray, self.optimizer().init(np.asarray(theta)))

    def step(self, theta, opt_state, reparam: Reparam, batch, t1: float, weights: CostWeights,
             robot: str = "two-link") -> StepResult:
        bg = batch_gradient(theta, reparam, batch, t1, weights, robot)
        if np.isfinite(bg.cost):
            updates, opt_state = self.optimizer().update(bg.grad, opt_state, theta)
            proposed = np.asarray(optax.apply_updates(np.asarray(theta), updates))
            theta = self.certificate.project_step(reparam, theta, proposed)
            opt_state = jax.tree.map(np.asarray, opt_state)  # host copies: picklable, device-free
        # Every state dropped: no information, so neither theta nor Adam's moments move.
        return StepResult(theta, opt_state, bg.cost, float(np.linalg.norm(bg.grad)), bg.n_dropped, len(batch[0]))


class CMAES(NamedTuple):
    """CMA-ES (the `cma` package) with step size sigma0 in theta (a log scale: 0.3 ~ 35 %).

    Candidates outside the certificate are restored onto it (`Certificate.restore`, anchored at the
    iterate) and evaluated there; CMA-ES is told that cost times 1 + |candidate - restored|^2, so that
    its distribution learns to stay inside. The reported iterate is CMA-ES's mean, restored likewise.
    """

    sigma0: float
    certificate: Certificate

    def init(self, theta: np.ndarray, seed: int):
        import cma

        es = cma.CMAEvolutionStrategy(np.asarray(theta), self.sigma0, {"seed": seed + 1, "verbose": -9})
        return {"es": es, "np_random": np.random.get_state()}

    def step(self, theta, opt_state, reparam: Reparam, batch, t1: float, weights: CostWeights,
             robot: str = "two-link") -> StepResult:
        es = opt_state["es"]
        np.random.set_state(opt_state["np_random"])  # cma samples from NumPy's global generator
        candidates = np.asarray(es.ask())
        restored = np.asarray([self.certificate.restore(reparam, c, theta) for c in candidates])
        # The current iterate is evaluated alongside, on the same batch, for the train-cost column.
        costs = candidate_costs(np.vstack([restored, theta[None]]), reparam, batch, t1, weights, robot)
        told = np.where(np.isfinite(costs[:-1]), costs[:-1], CMA_PENALTY)
        told = told * (1.0 + np.sum((candidates - restored) ** 2, axis=1))
        es.tell(list(candidates), told.tolist())
        state = {"es": es, "np_random": np.random.get_state()}
        n_bad = int(np.sum(~np.isfinite(costs[:-1])))
        mean = self.certificate.restore(reparam, np.asarray(es.mean, np.float64), theta)
        return StepResult(mean, state, float(costs[-1]), None, n_bad, len(costs) * len(batch[0]))


class RandomSearch(NamedTuple):
    """Plain random search: each iteration draws `popsize` candidates start + sigma0 N(0, I) in theta,
    restores each onto the certificate (anchored at the start), and moves the iterate to the best of
    them if it beats the iterate on the same batch. The baseline a gradient tuner should beat."""

    sigma0: float
    certificate: Certificate
    popsize: int = 12

    def init(self, theta: np.ndarray, seed: int):
        return {"start": np.asarray(theta, np.float64), "rng": np.random.default_rng(seed + 1).bit_generator.state}

    def step(self, theta, opt_state, reparam: Reparam, batch, t1: float, weights: CostWeights,
             robot: str = "two-link") -> StepResult:
        rng = np.random.default_rng()
        rng.bit_generator.state = opt_state["rng"]
        start = opt_state["start"]
        draws = start + self.sigma0 * rng.standard_normal((self.popsize, start.size))
        candidates = np.asarray([self.certificate.restore(reparam, c, start) for c in draws])
        costs = candidate_costs(np.vstack([candidates, theta[None]]), reparam, batch, t1, weights, robot)
        best = int(np.argmin(costs[:-1]))
        if costs[best] < costs[-1]:
            theta = candidates[best]
        state = {"start": start, "rng": rng.bit_generator.state}
        n_bad = int(np.sum(~np.isfinite(costs[:-1])))
        return StepResult(theta, state, float(costs[-1]), None, n_bad, len(costs) * len(batch[0]))


METHODS = ("adam", "cmaes", "random")


def make_method(name: str, lr: float, sigma0: float, certificate: Certificate):
    """Adam(lr) for 'adam', CMAES(sigma0) for 'cmaes' (which needs the optional `cma` package),
    RandomSearch(sigma0) for 'random'; each keeps its iterates inside `certificate`."""
    if name == "adam":
        return Adam(lr, certificate)
    if name == "cmaes":
        try:
            import cma  # noqa: F401
        except ImportError:
            raise ValueError("--method cmaes needs the cma package: pip install -e .[bench]") from None
        return CMAES(sigma0, certificate)
    if name == "random":
        return RandomSearch(sigma0, certificate)
    raise ValueError(f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
