"""Controller gains: the paper's values, their admissible ranges and the gains JSON.

The gains JSON (docs/metrics.md) is one object with a subset of the keys of `SFFTACGains`; missing keys
take the paper's values and unknown keys are an error. Every command reads and writes it through
`load_gains` / `gains_to_dict`.
"""

import json
import math
import os
from dataclasses import fields

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike


class GainsError(ValueError):
    """A gains file or value that cannot be used; the message names the key and its range."""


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


GAIN_KEYS: tuple[str, ...] = tuple(f.name for f in fields(SFFTACGains))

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
    lo, lo_in, hi, hi_in = ADMISSIBLE[key]
    return f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


GAMMA2_MAX = 1000.0
"""Largest gamma2 accepted: |x|^1000 is already no control law anyone runs, and 2^((1 + gamma2) / 2) stays finite."""


def check_admissible(gains: SFFTACGains) -> SFFTACGains:
    """Raise GainsError naming the first key outside its range; return `gains` otherwise."""
    for key in GAIN_KEYS:
        value = getattr(gains, key)
        arr = jnp.asarray(value)
        if arr.shape != ():
            raise GainsError(f"gain {key!r} must be a scalar, got shape {arr.shape}")
        x = float(arr)
        lo, lo_in, hi, hi_in = ADMISSIBLE[key]
        ok = math.isfinite(x) and (x >= lo if lo_in else x > lo) and (x <= hi if hi_in else x < hi)
        if not ok:
            raise GainsError(f"gain {key!r} = {x!r} is outside its admissible range {admissible_range(key)}")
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


METADATA_KEY = "certificate"
"""The one key of a gains JSON that is not a gain: an object of information written with the gains
(their certified bounds, see `sfftac_jax.bounds.gains_with_certificate`), ignored on reading, since
the bounds are recomputed from the gains wherever they are reported."""


def gains_from_dict(data: dict, source: str = "gains") -> SFFTACGains:
    """Paper gains overridden by `data`; unknown keys and non-numbers are GainsErrors."""
    if not isinstance(data, dict):
        raise GainsError(f"{source}: expected a JSON object of gains, got {type(data).__name__}")
    if METADATA_KEY in data:
        if not isinstance(data[METADATA_KEY], dict):
            raise GainsError(f"{source}: {METADATA_KEY!r} must be a JSON object (information, not a gain)")
        data = {k: v for k, v in data.items() if k != METADATA_KEY}
    unknown = sorted(set(data) - set(GAIN_KEYS))
    if unknown:
        raise GainsError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; known keys: {' '.join(GAIN_KEYS)}")
    values = {}
    for key, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise GainsError(f"{source}: gain {key!r} must be a number, got {_short(value)}")
        try:
            values[key] = float(value)
        except OverflowError:  # an integer beyond float64 (400 digits)
            raise GainsError(f"{source}: gain {key!r} is an integer too large for a float64 "
                             f"({value.bit_length()} bits)") from None
    return check_admissible(SFFTACGains(**values))


def _short(value, limit: int = 80) -> str:
    """repr(value) cut to `limit` characters, so that an error stays one readable line."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs: list) -> dict:
    """json object_pairs_hook: a key given twice is an error (json.load would keep the last silently)."""
    out = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def load_gains(path: str | os.PathLike) -> SFFTACGains:
    """Read a gains JSON file (docs/metrics.md format) and check it."""
    try:
        with open(path) as f:
            data = json.load(f, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as e:
        raise GainsError(f"gains file {str(path)!r}: key {e.args[0]!r} is given more than once") from None
    except RecursionError:
        raise GainsError(f"gains file {str(path)!r} is nested too deeply to be a gains object") from None
    except FileNotFoundError:
        raise GainsError(f"gains file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as e:
        raise GainsError(f"gains file {str(path)!r} cannot be read: {e}") from None
    except json.JSONDecodeError as e:
        raise GainsError(f"gains file {str(path)!r} is not valid JSON: {e}") from None
    except ValueError as e:  # an integer of more than 4300 digits (Python's int-to-str limit)
        raise GainsError(f"gains file {str(path)!r} cannot be read as JSON: {e}") from None
    return gains_from_dict(data, source=f"gains file {str(path)!r}")


def gains_to_dict(gains: SFFTACGains) -> dict[str, float]:
    """All keys of the gains JSON, as Python floats."""
    return {key: float(getattr(gains, key)) for key in GAIN_KEYS}


def as_arrays(gains: SFFTACGains) -> SFFTACGains:
    """The same gains with every field a float64 array (so they are traced, not baked in, by jit)."""
    return SFFTACGains(**{k: jnp.asarray(getattr(gains, k), dtype=jnp.float64) for k in GAIN_KEYS})


class NSFTSMCParams(eqx.Module):
    """NSFTSMC baseline parameters (eq. 58-59), the paper's values."""

    Gamma1: ArrayLike = 2.0
    Gamma2: ArrayLike = 5.0 / 3.0
    b0: ArrayLike = 2.0
    b1: ArrayLike = 0.5
    b2: ArrayLike = 0.3
    zeta1: ArrayLike = 1.0
    zeta2: ArrayLike = 2.0
    delta: ArrayLike = 0.01
    u_max: ArrayLike = 30.0
