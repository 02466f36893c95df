"""The one reparametrisation: an unconstrained vector theta (P,) <-> a controller's admissible parameters.

Every key is mapped by the kind of its admissible range (the controller's `admissible` table; SFFTAC's is
`sfftac_jax.gains.ADMISSIBLE`), so an iterate of any optimiser is admissible by construction; for SFFTAC:

    (0, inf)       g = exp(theta)                     k2 k3 lambda2 lambda3 c1..c4 varpi2 (above its floor)
    [lo, inf)      g = lo * exp(|theta|)              k1, lambda1 (lo = 1); varpi2 (lo = the floor)
    (0, 1)         g = sigmoid(theta)                 gamma1
    (1, inf)       g = 1 + exp(theta)                 gamma2

Log scales suit gains that range over decades and make one learning rate fit all of them. The
closed lower bounds use a reflection, |theta|, rather than lo + exp(theta): the paper's k1 = 1
and lambda1 = 1 lie on the bound, which lo + exp(theta) reaches only at theta = -inf, while the
reflection starts there at theta = 0 with a unit slope and can move away in one step. theta is
clipped to [-THETA_MAX, THETA_MAX] so that float64 never rounds sigmoid to 1 or 1 + exp to 1.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from sfftac_jax.controllers import SFFTAC, AbstractController
from sfftac_jax.gains import GAMMA2_MAX
from sfftac_jax.parameters import POSITIVE, as_arrays, keys

TUNABLE: tuple[str, ...] = SFFTAC.tunable
"""SFFTAC gains the tuner may change (all of them by default; `--freeze` holds some at their start value).

varpi1 is held: it sets the steady-state error directly (at the paper gains with varpi2 = 0.03,
varpi1 0.001 -> 0.01 raised it from 4.3e-3 to 1.2e-2 rad), while varpi2 costs little accuracy
and controls the gradient hazard (docs/tuning.md).
"""

VARPI2_FLOOR = 0.03
"""Default lower bound on varpi2 while tuning [-]: the smallest value at which every gradient of
the measured panel was finite and matched finite differences (docs/tuning.md)."""

VARPI2_FLOOR_MAX = 1.0
"""Largest --varpi2-floor accepted: varpi2 is the width of rho's boundary layer (eq. 36; the paper's 0.001), and a
floor above 1 would hold it wider than the whole tracking error the tuner works on (1e300 ran to meaningless gains)."""

THETA_MAX = 30.0
ABOVE_ONE_THETA_MAX = math.log(GAMMA2_MAX - 2.0)
"""theta's cap for gamma2 = 1 + exp(theta): gamma2 <= GAMMA2_MAX - 1 (round-off margin), as check_admissible needs."""
"""|theta| bound: sigmoid(30) = 1 - 9e-14 < 1 and 1 + exp(-30) > 1 in float64."""


def _kind(key: str, varpi2_floor: float, admissible: dict) -> tuple[str, float, float]:
    """('positive' | 'floor' | 'unit' | 'interval' | 'above_one', lower bound, upper bound) from the admissible
    range of key. [0, inf) is tuned as (0, inf): a tuned gain of exactly 0 is a term switched off, which a log
    scale reaches only in the limit; (lo, hi) other than (0, 1) is lo + (hi - lo) sigmoid(theta)."""
    if key == "varpi2":
        return "floor", varpi2_floor, math.inf
    lo, lo_in, hi, _ = admissible.get(key, POSITIVE)
    if lo == 0.0 and math.isinf(hi):
        return "positive", 0.0, hi
    if lo_in and lo > 0.0:
        return "floor", lo, hi
    if lo == 0.0 and hi == 1.0:
        return "unit", 0.0, 1.0
    if lo == 1.0 and math.isinf(hi):
        return "above_one", 1.0, hi
    if math.isfinite(lo) and math.isfinite(hi):
        return "interval", lo, hi
    raise ValueError(f"no reparametrisation for the admissible range of {key!r}")


class Reparam(eqx.Module):
    """theta (P,) over the free keys <-> parameters; frozen and untuned keys keep `base`'s values.

    base: the starting parameters as float64 arrays (SFFTAC: with varpi2 raised to the floor if below it);
    controller: the controller class whose `admissible` ranges and `tunable` keys apply (default SFFTAC).
    """

    free: tuple[str, ...] = eqx.field(static=True)
    varpi2_floor: float = eqx.field(static=True)
    controller: type = eqx.field(static=True)
    base: eqx.Module

    def __init__(self, start: eqx.Module, free: tuple[str, ...] | None = None, varpi2_floor: float = VARPI2_FLOOR,
                 controller: type[AbstractController] = SFFTAC):
        tunable = controller.tunable
        free = tunable if free is None else free
        unknown = [k for k in free if k not in tunable]
        if unknown:
            raise ValueError(f"not tunable: {', '.join(unknown)}; tunable keys: {' '.join(tunable)}")
        self.controller = controller
        self.free = tuple(k for k in tunable if k in free)
        self.varpi2_floor = float(varpi2_floor)
        if not 0.0 < self.varpi2_floor <= VARPI2_FLOOR_MAX:
            raise ValueError(f"--varpi2-floor must lie in (0, {VARPI2_FLOOR_MAX:g}], got {self.varpi2_floor:g}")
        if "varpi2" in keys(type(start)):
            start = eqx.tree_at(lambda g: g.varpi2, start, max(float(start.varpi2), self.varpi2_floor))
        self.base = as_arrays(start)

    @property
    def size(self) -> int:
        return len(self.free)

    def values(self, theta: Float[Array, " P"]) -> list:
        """The free keys' values for any finite theta, each inside its admissible range."""
        theta = jnp.clip(jnp.asarray(theta, dtype=jnp.float64), -THETA_MAX, THETA_MAX)
        values = []
        for i, key in enumerate(self.free):
            kind, lo, hi = _kind(key, self.varpi2_floor, self.controller.admissible)
            th = theta[i]
            if kind == "positive":
                values.append(jnp.exp(th))
            elif kind == "floor":
                # where(th >= 0, th, -th): |th| with slope +1 at 0, so a start on the bound can move.
                values.append(lo * jnp.exp(jnp.where(th >= 0, th, -th)))
            elif kind == "unit":
                values.append(jax.nn.sigmoid(th))
            elif kind == "interval":
                values.append(lo + (hi - lo) * jax.nn.sigmoid(th))
            else:  # capped so that gamma2 stays within GAMMA2_MAX (beyond it the certificate overflows)
                values.append(1.0 + jnp.exp(jnp.minimum(th, ABOVE_ONE_THETA_MAX)))
        return values

    def to_gains(self, theta: Float[Array, " P"]) -> eqx.Module:
        """Admissible parameters for any finite theta (jit-, grad- and vmap-able)."""
        return eqx.tree_at(lambda g: [getattr(g, k) for k in self.free], self.base, self.values(theta))

    to_params = to_gains

    def apply(self, theta: Float[Array, " P"], loop):
        """`loop` with its controller's free keys set from theta (its other parameters, u_max included, kept)."""
        return eqx.tree_at(lambda lp: [getattr(lp.controller.params, k) for k in self.free], loop, self.values(theta))

    def from_gains(self, gains: eqx.Module) -> np.ndarray:
        """theta (P,) with to_gains(theta) == gains on the free keys (a value below a floor maps to
        the floor; the reflection's branch theta >= 0 is taken)."""
        theta = []
        for key in self.free:
            kind, lo, hi = _kind(key, self.varpi2_floor, self.controller.admissible)
            g = float(getattr(gains, key))
            if kind == "positive":
                th = math.log(g)
            elif kind == "floor":
                th = math.log(max(g, lo) / lo)
            elif kind == "unit":
                th = math.log(g) - math.log1p(-g)
            elif kind == "interval":
                x = (g - lo) / (hi - lo)
                th = math.log(x) - math.log1p(-x)
            else:
                th = min(math.log(g - 1.0), ABOVE_ONE_THETA_MAX)
            theta.append(min(max(th, -THETA_MAX), THETA_MAX))
        return np.asarray(theta, dtype=np.float64)

    def start(self) -> np.ndarray:
        """theta of the starting gains (after the varpi2 floor)."""
        return self.from_gains(self.base)


def parse_freeze(text: str | None, controller: type[AbstractController] = SFFTAC) -> tuple[str, ...]:
    """'k1,lambda1' -> the free keys (the controller's tunable ones minus those); ValueError naming any unknown
    key. None (no --freeze) frees every key; a list without a key (',' or '') is an error, not "nothing frozen"."""
    TUNABLE = controller.tunable  # noqa: N806 (the name of the messages below)
    all_keys = keys(controller.params_class)
    if text is None:
        return TUNABLE
    frozen = [k.strip() for k in text.split(",") if k.strip()]
    if not frozen:
        raise ValueError(f"--freeze {text!r} names no gain; list keys (e.g. k1,lambda1) or leave it out")
    unknown = [k for k in frozen if k not in TUNABLE]
    if unknown:
        hint = " (a gain of the JSON, but not tuned)" if all(k in all_keys for k in unknown) else ""
        raise ValueError(f"--freeze: unknown key(s) {', '.join(unknown)}{hint}; tunable keys: {' '.join(TUNABLE)}")
    free = tuple(k for k in TUNABLE if k not in frozen)
    if not free:
        raise ValueError("--freeze: every tunable key is frozen; nothing left to tune")
    return free
