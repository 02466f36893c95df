"""Controller gains: the paper's values, their admissible ranges and the gains JSON.

The gains JSON (docs/metrics.md) is one object with a subset of the keys of `SFFTACGains`; missing keys
take the paper's values and unknown keys are an error. Every command reads and writes it through
`load_gains` / `gains_to_dict`.
"""

import math
import os

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike

from .parameters import METADATA_KEY, GainsError, check_ranges, keys, range_text, read_json, to_dict, values_from_dict
from .parameters import as_arrays as _as_arrays

__all__ = ["ADMISSIBLE", "GAIN_KEYS", "GAMMA2_MAX", "METADATA_KEY", "GainsError", "SFFTACGains",
           "admissible_range", "as_arrays", "check_admissible", "gains_from_dict", "gains_to_dict", "load_gains"]


class SFFTACGains(eqx.Module):
    """SFFTAC parameters (eq. 21-23, 34-39); defaults are the paper's (Section IV).

    Every field is a leaf, so `jax.grad` and optax see all of them. Admissibility is checked by
    `check_admissible`, not in `__init__`, because gains are also built from traced values.
    """

    k1: ArrayLike = 1.0
    k2: ArrayLike = 2.0
    k3: ArrayLike = 2.0
    lambda1: ArrayLike = 1.0
    lambda2: ArrayLike = 2.0
    lambda3: ArrayLike = 2.0
    gamma1: ArrayLike = 5.0 / 9.0
    gamma2: ArrayLike = 7.0 / 5.0
    c1: ArrayLike = 1.0
    c2: ArrayLike = 0.5
    c3: ArrayLike = 1.0
    c4: ArrayLike = 1.0
    varpi1: ArrayLike = 0.001
    varpi2: ArrayLike = 0.001
    sigma1: ArrayLike = 6.0
    sigma2: ArrayLike = 8.0
    sigma3: ArrayLike = 12.0
    sigma4: ArrayLike = 0.1
    u_max: ArrayLike = 30.0


GAIN_KEYS: tuple[str, ...] = keys(SFFTACGains)

# (low, low_inclusive, high, high_inclusive): the paper's conditions (eq. 23, 34, 37, 38).
ADMISSIBLE: dict[str, tuple[float, bool, float, bool]] = {
    key: (0.0, False, math.inf, False) for key in GAIN_KEYS
}
ADMISSIBLE.update(
    k1=(1.0, True, math.inf, False),
    lambda1=(1.0, True, math.inf, False),
    gamma1=(0.0, False, 1.0, False),
    gamma2=(1.0, False, math.inf, False),
)


def admissible_range(key: str) -> str:
    """The range of `key` in interval notation, e.g. '(0, 1)' or '[1, inf)'."""
    return range_text(ADMISSIBLE[key])


GAMMA2_MAX = 1000.0
"""Largest gamma2 accepted: |x|^1000 is already no control law anyone runs, and 2^((1 + gamma2) / 2) stays finite."""


def check_admissible(gains: SFFTACGains) -> SFFTACGains:
    """Raise GainsError naming the first key outside its range; return `gains` otherwise."""
    check_ranges(gains, ADMISSIBLE)
    # The exponents of eq. (52), rho1 = (1 + gamma1) / 2 < 1 < rho2 = (1 + gamma2) / 2, must hold in float64 too, or
    # T_max (eq. 54) divides by zero after the whole solve: gamma1 = 0.9999999999999999 rounds rho1 to 1.
    for key, bad, limit in (("gamma1", lambda r: not r < 1.0, "<= 0.9999999999999998"),
                            ("gamma2", lambda r: not r > 1.0, ">= 1.0000000000000004")):
        x = float(jnp.asarray(getattr(gains, key)))
        if bad((1.0 + x) / 2.0):
            raise GainsError(f"gain {key!r} = {x!r} is outside its admissible range {admissible_range(key)} in "
                             f"float64: (1 + {key}) / 2 rounds to 1 and the fixed-time bound is undefined; "
                             f"use {key} {limit}")
    # 2^((1 + gamma2) / 2) of eq. (52) overflows float64 beyond gamma2 ~ 2047, and T_max with it.
    x = float(jnp.asarray(gains.gamma2))
    if x > GAMMA2_MAX:
        raise GainsError(f"gain 'gamma2' = {x!r} is above {GAMMA2_MAX:g}: the fixed-time bound (eq. 52, 54) "
                         f"overflows float64; use 1 < gamma2 <= {GAMMA2_MAX:g}")
    return gains


def gains_from_dict(data: dict, source: str = "gains") -> SFFTACGains:
    """Paper gains overridden by `data`; unknown keys and non-numbers are GainsErrors."""
    values = values_from_dict(SFFTACGains, data, source)
    return check_admissible(SFFTACGains(**values))


def load_gains(path: str | os.PathLike) -> SFFTACGains:
    """Read a gains JSON file (docs/metrics.md format) and check it."""
    data = read_json(path, "gains file")
    return gains_from_dict(data, source=f"gains file {str(path)!r}")


def gains_to_dict(gains: SFFTACGains) -> dict[str, float]:
    """All keys of the gains JSON, as Python floats."""
    return to_dict(gains)


def as_arrays(gains: SFFTACGains) -> SFFTACGains:
    """The same gains with every field a float64 array (so they are traced, not baked in, by jit)."""
    return _as_arrays(gains)
