"""The optimisers behind `--method`: Adam on forward-mode gradients, CMA-ES and random search (black box).

All work in the same unconstrained theta of `tuning.params.Reparam`, on the same batch of (state,
plant) rows of iteration k, keep every iterate inside the certificate T_max <= --max-t-max
(`tuning.certificate`), and report per iteration the batch cost of the iterate they started from,
so that their history.csv files compare column for column (rollouts used, wall seconds, held-out cost).

Each keeps its state as data only (a dict of numbers, strings and arrays), which `tuning.checkpoint`
stores without pickle, and checks a stored one with `check_state` before a resumed run uses it.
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


def _check_array(value, shape: tuple, what: str) -> np.ndarray:
    """value if it is a float64 array of `shape` (None in shape: any length), else ValueError."""
    if not (isinstance(value, np.ndarray) and value.dtype == np.float64 and value.ndim == len(shape)
            and all(n is None or n == m for n, m in zip(shape, value.shape, strict=True))):
        got = f"{value.dtype} array of shape {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__
        raise ValueError(f"{what} is a {got}, not float64 of shape {shape}")
    return value


def _check_keys(opt_state, keys: tuple) -> None:
    if not isinstance(opt_state, dict) or set(opt_state) != set(keys):
        got = sorted(opt_state) if isinstance(opt_state, dict) else type(opt_state).__name__
        raise ValueError(f"expected the keys {', '.join(keys)}, got {got}")


class Adam(NamedTuple):
    """Adam on the clipped batch gradient. Its state is optax's, stored as {tree path: leaf} (e.g.
    '[1][0].mu') and rebuilt on the tree of a fresh optax state, so that no optax class is stored."""

    lr: float
    certificate: Certificate

    def optimizer(self) -> optax.GradientTransformation:
        return optax.chain(optax.clip_by_global_norm(GRAD_CLIP), optax.adam(self.lr))

    def init(self, theta: np.ndarray, seed: int) -> dict:
        return _named_leaves(self.optimizer().init(np.asarray(theta)))

    def optax_state(self, opt_state: dict, theta: np.ndarray):
        """The optax state whose leaves opt_state names, on the tree of a fresh one for theta's shape;
        ValueError if the names, shapes or dtypes differ from that fresh state's."""
        template, treedef = jax.tree_util.tree_flatten_with_path(self.optimizer().init(np.asarray(theta)))
        names = [jax.tree_util.keystr(path) for path, _ in template]
        _check_keys(opt_state, tuple(names))
        for name, (_, leaf) in zip(names, template, strict=True):
            value = opt_state[name]
            if not isinstance(value, np.ndarray) or value.shape != np.shape(leaf) or value.dtype != leaf.dtype:
                raise ValueError(f"Adam's {name} is not a {leaf.dtype} array of shape {np.shape(leaf)}")
        return jax.tree_util.tree_unflatten(treedef, [opt_state[name] for name in names])

    def check_state(self, opt_state, theta: np.ndarray) -> None:
        self.optax_state(opt_state, theta)

    def step(self, theta, opt_state, reparam: Reparam, batch, t1: float, weights: CostWeights,
             loop) -> StepResult:
        bg = batch_gradient(theta, reparam, batch, t1, weights, loop)
        if np.isfinite(bg.cost):
            updates, new = self.optimizer().update(bg.grad, self.optax_state(opt_state, theta), theta)
            proposed = np.asarray(optax.apply_updates(np.asarray(theta), updates))
            theta = self.certificate.project_step(reparam, theta, proposed)
            opt_state = _named_leaves(new)
        # Every state dropped: no information, so neither theta nor Adam's moments move.
        return StepResult(theta, opt_state, bg.cost, float(np.linalg.norm(bg.grad)), bg.n_dropped, len(batch[0]))


def _named_leaves(tree) -> dict:
    """{tree path: host copy of the leaf} of an optax state: data for the checkpoint, device-free."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


CMA_KEYS = ("seed", "x0", "solutions", "told")


class CMAES(NamedTuple):
    """CMA-ES (the `cma` package) with step size sigma0 in theta (a log scale: 0.3 ~ 35 %).

    Candidates outside the certificate are restored onto it (`Certificate.restore`, anchored at the
    iterate) and evaluated there; CMA-ES is told that cost times 1 + |candidate - restored|^2, so that
    its distribution learns to stay inside. The reported iterate is CMA-ES's mean, restored likewise.

    The state is data: cma's seed, the start x0 and every generation's candidates (G, popsize, d) and
    told costs (G, popsize). Each step builds a fresh strategy from seed and x0 and replays the G
    generations (ask, which must return the stored candidates again, then tell the stored costs):
    cma draws from NumPy's global generator, which its constructor seeds, so the replay reproduces
    the strategy and its random stream exactly, about 1 ms per generation. A resumed run thus runs
    the same code as an uninterrupted one. The caller's global NumPy random state is left as it was.
    """

    sigma0: float
    certificate: Certificate

    def init(self, theta: np.ndarray, seed: int) -> dict:
        x0 = np.array(theta, np.float64)
        # cma reads seed 0 as "seed from the clock": seed + 1, wrapped into cma's range [1, 2^32 - 1].
        return {"seed": 1 + seed % (2**32 - 1), "x0": x0, "solutions": np.empty((0, 0, x0.size)),
                "told": np.empty((0, 0))}

    def strategy(self, opt_state: dict):
        """A cma.CMAEvolutionStrategy in the state opt_state records; ValueError if it does not replay.
        Leaves NumPy's global random state where the replay ends (the stream of the next ask)."""
        import cma

        es = cma.CMAEvolutionStrategy(opt_state["x0"], self.sigma0, {"seed": opt_state["seed"], "verbose": -9})
        for g, (stored, told) in enumerate(zip(opt_state["solutions"], opt_state["told"], strict=True)):
            candidates = np.asarray(es.ask())
            if not np.array_equal(candidates, stored):
                raise ValueError(f"CMA-ES generation {g + 1} does not replay (written by another version of cma?)")
            es.tell(list(candidates), told.tolist())
        return es

    def check_state(self, opt_state, theta: np.ndarray) -> None:
        _check_keys(opt_state, CMA_KEYS)
        seed = opt_state["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or not 1 <= seed < 2**32:
            raise ValueError(f"CMA-ES seed {seed!r} is not an integer in [1, 2^32)")
        d = np.size(theta)
        _check_array(opt_state["x0"], (d,), "CMA-ES x0")
        solutions = _check_array(opt_state["solutions"], (None, None, d), "CMA-ES solutions")
        _check_array(opt_state["told"], solutions.shape[:2], "CMA-ES told costs")
        outer = np.random.get_state()
        try:
            self.strategy(opt_state)
        finally:
            np.random.set_state(outer)

    def step(self, theta, opt_state, reparam: Reparam, batch, t1: float, weights: CostWeights,
             loop) -> StepResult:
        outer = np.random.get_state()
        try:
            es = self.strategy(opt_state)
            candidates = np.asarray(es.ask())
            restored = np.asarray([self.certificate.restore(reparam, c, theta) for c in candidates])
            # The current iterate is evaluated alongside, on the same batch, for the train-cost column.
            costs = candidate_costs(np.vstack([restored, theta[None]]), reparam, batch, t1, weights, loop)
            told = np.where(np.isfinite(costs[:-1]), costs[:-1], CMA_PENALTY)
            told = told * (1.0 + np.sum((candidates - restored) ** 2, axis=1))
            es.tell(list(candidates), told.tolist())
        finally:
            np.random.set_state(outer)
        generations = len(opt_state["solutions"])
        state = dict(
            opt_state,
            solutions=np.concatenate([opt_state["solutions"], candidates[None]]) if generations else candidates[None],
            told=np.concatenate([opt_state["told"], told[None]]) if generations else told[None],
        )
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

    def init(self, theta: np.ndarray, seed: int) -> dict:
        return {"start": np.asarray(theta, np.float64), "rng": np.random.default_rng(seed + 1).bit_generator.state}

    def check_state(self, opt_state, theta: np.ndarray) -> None:
        _check_keys(opt_state, ("start", "rng"))
        _check_array(opt_state["start"], (np.size(theta),), "random search's start")
        try:
            np.random.default_rng().bit_generator.state = opt_state["rng"]  # PCG64 checks its own state
        except (TypeError, ValueError, KeyError) as e:
            raise ValueError(f"random search's generator state is not a PCG64 state ({e})") from None

    def step(self, theta, opt_state, reparam: Reparam, batch, t1: float, weights: CostWeights,
             loop) -> StepResult:
        rng = np.random.default_rng()
        rng.bit_generator.state = opt_state["rng"]
        start = opt_state["start"]
        draws = start + self.sigma0 * rng.standard_normal((self.popsize, start.size))
        candidates = np.asarray([self.certificate.restore(reparam, c, start) for c in draws])
        costs = candidate_costs(np.vstack([candidates, theta[None]]), reparam, batch, t1, weights, loop)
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
