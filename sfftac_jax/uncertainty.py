"""Plant uncertainty: a distribution over the true plant while the controller's nominal model stays fixed.

Two-link arm: the true arm's m1, m2, J1, J2 are each scaled by an independent factor drawn from
U[1 - spread, 1 + spread], and a tip payload drawn from U[lo, hi] kg is added to m2 (the arm's m2 is
a point mass at the tip of link 2, so a payload there adds to m2 exactly). Lengths and g are kept.
The controller still sees the paper's nominal model (m1 = 1.2 kg, m2 = 0.4 kg).

An arm from a robot description (robots.URDFArm): each link's whole spatial inertia is scaled by its
own factor from U[1 - spread, 1 + spread], and the payload is a point mass at the origin of the last
link's frame. The controller sees the robot's nominal model (every link 0.8 of the true one).

A batch of plants is one arm (`TwoLinkArm`, `URDFArm`) whose array leaves have a leading axis N, so one compiled
function maps over (initial state, plant) pairs (`plant_row`, `montecarlo.run_rollouts(plants=...)`).

What a spread scales and how is the arm's own (`box_size`, `scaled`, `scaled_names`, `parameter_arrays`:
plant.py, robots/urdf_arm.py); this module draws the factors and never asks which arm it has.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .plant import PLANT_FIELDS as PLANT_FIELDS  # the two-link arm's fields (plant.py), read here by tuning/gap.py
from .plant import SCALED as SCALED  # and those of them a spread scales
from .plant import AbstractManipulator, paper_true_arm


class PlantSpread(NamedTuple):
    """spread S in [0, 1): each of m1, m2, J1, J2 times U[1 - S, 1 + S]; payload (lo, hi) kg added to m2.
    On an arm from a URDF: every link's spatial inertia times its own factor, the payload a point mass at the
    last link's frame origin (`sample_plants`)."""

    spread: float = 0.0
    payload: tuple[float, float] = (0.0, 0.0)

    @property
    def is_nominal(self) -> bool:
        """True when every drawn plant is the true nominal plant itself."""
        return self.spread == 0.0 and self.payload == (0.0, 0.0)

    def describe(self, nominal: AbstractManipulator | None = None) -> dict:
        """The spread as written to summaries; `nominal` is the arm it perturbs (default the paper's), which
        decides what is scaled (`sample_plants`): m1, m2, J1, J2, or every link of an arm from a URDF."""
        scaled = (paper_true_arm() if nominal is None else nominal).scaled_names()
        return {"plant_spread": self.spread, "payload": list(self.payload), "scaled": scaled}


def check_spread(spread: float) -> float:
    """A plant spread must lie in [0, 1) (a factor 1 - S must stay positive)."""
    spread = float(spread)
    if not (math.isfinite(spread) and 0.0 <= spread < 1.0):
        raise ValueError(f"--plant-spread must lie in [0, 1), got {spread:g}")
    return spread


PAYLOAD_MAX = 100.0
"""Largest payload [kg] accepted: far beyond what any arm here holds against gravity within its torque limits (the
two-link arm's 30 N m holds under 2 kg at its 1.8 m reach); 1e300 kg made M(q) of that size and the run meaningless."""


def parse_payload(text: str) -> tuple[float, float]:
    """'LO:HI' (kg) -> (lo, hi) with 0 <= lo <= hi <= PAYLOAD_MAX; ValueError naming what is wrong."""
    parts = str(text).split(":")
    if len(parts) != 2:
        raise ValueError(f"--payload {text!r}: expected LO:HI in kg, e.g. 0:0.5")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--payload {text!r}: LO and HI must be numbers, e.g. 0:0.5") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"--payload {text!r}: LO and HI must be finite")
    if lo < 0:
        raise ValueError(f"--payload {text!r}: a payload cannot be negative (LO = {lo:g} kg)")
    if lo > hi:
        raise ValueError(f"--payload {text!r}: the range is reversed (LO = {lo:g} > HI = {hi:g} kg)")
    if hi > PAYLOAD_MAX:
        raise ValueError(f"--payload {text!r}: HI = {hi:g} kg exceeds the largest payload accepted, {PAYLOAD_MAX:g} kg")
    return lo, hi


def batch_of(plant: AbstractManipulator, n: int) -> AbstractManipulator:
    """n copies of one plant, as a batch (every leaf a float64 array with a leading axis n)."""
    return jax.tree.map(lambda a: np.repeat(np.asarray(a, np.float64)[None], n, axis=0), plant)


def sample_plants(
    key: jax.Array, n: int, spread: PlantSpread, nominal: AbstractManipulator | None = None
) -> AbstractManipulator:
    """n true plants drawn around `nominal` (default: the paper's true arm), a batch with leading axis n.

    With spread 0 and payload 0:0 every plant equals `nominal` exactly (no factor is applied). Plant i is
    nominal.scaled(factors[i], payload[i]), factors (n, box_size) from U[1 - S, 1 + S] on one half of `key`
    and payload (n,) from U[lo, hi] on the other (the two-link arm's draws of every earlier run).
    """
    nominal = paper_true_arm() if nominal is None else nominal
    if spread.is_nominal:
        return batch_of(nominal, n)
    return _draw_plants(key, n, nominal, (1.0 - spread.spread, 1.0 + spread.spread), spread.payload)


def sample_heavy_plants(
    key: jax.Array, n: int, spread: PlantSpread, nominal: AbstractManipulator | None = None
) -> AbstractManipulator:
    """n plants from the heavy half of the box of `spread`: every factor from U[1, 1 + S] and the payload from
    U[(lo + hi) / 2, hi], drawn as `sample_plants` draws (one half of `key` each). The tail of the uncertain
    plants, where gravity takes most of the torque limit (tuning.frontier's hard set)."""
    nominal = paper_true_arm() if nominal is None else nominal
    lo, hi = spread.payload
    return _draw_plants(key, n, nominal, (1.0, 1.0 + spread.spread), (0.5 * (lo + hi), hi))


def _draw_plants(key, n: int, nominal: AbstractManipulator, factor_range, payload_range) -> AbstractManipulator:
    """nominal.scaled(factors[i], payload[i]) for i < n: factors (n, box_size) from U[factor_range] on one half
    of `key`, payload (n,) from U[payload_range] on the other."""
    k_scale, k_payload = jax.random.split(key)
    factors = np.asarray(jax.random.uniform(k_scale, (n, nominal.box_size), jnp.float64, *factor_range))
    payload = np.asarray(jax.random.uniform(k_payload, (n,), jnp.float64, *payload_range))
    return batch_of(nominal, n).scaled(factors, payload)  # NumPy in, NumPy leaves out (host arrays, as batch_of's)


def scaled_plant(nominal: AbstractManipulator, factors, payload) -> AbstractManipulator:
    """One true plant inside the uncertainty box, differentiably (jnp): `nominal` with the fields a spread
    scales times `factors` (two-link: m1, m2, J1, J2; an arm from a URDF: every link's inertia) and `payload`
    kg added as `sample_plants` adds it. `box_size(nominal)` factors."""
    return nominal.scaled(jnp.asarray(factors), payload)


def box_size(nominal: AbstractManipulator) -> int:
    """How many factors `scaled_plant` takes for this arm."""
    return nominal.box_size


def plant_row(plants: AbstractManipulator, i) -> AbstractManipulator:
    """Plant i of a batch (works on host arrays and inside jit with a traced i)."""
    return jax.tree.map(lambda a: a[i], plants)


def plants_to_arrays(plants: AbstractManipulator, prefix: str = "plant_") -> dict[str, np.ndarray]:
    """The batch's parameters as named arrays with leading axis N (the plant_* fields of montecarlo.npz):
    two-link: l1, l2, m1, m2, J1, J2, g, each (N,); an arm from a description: link_scale (N, n),
    payload (N,), armature (N, n)."""
    return plants.parameter_arrays(prefix)
