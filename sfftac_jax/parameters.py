"""A controller's parameters: an equinox Module of scalar leaves, an admissible range per key, and its JSON.

Every controller (sfftac_jax.controllers) declares its parameter class and a table
{key: (low, low_inclusive, high, high_inclusive)}; this module checks a parameter set against the
table, reads and writes the JSON object of docs/metrics.md (a subset of the keys; missing keys take
the defaults; unknown keys, duplicates and non-numbers are errors) and makes every leaf a float64
array so that jit traces the values instead of baking them in. `sfftac_jax.gains` is this for SFFTAC,
plus the conditions of its fixed-time certificate.
"""

import json
import math
import os
from dataclasses import fields

import equinox as eqx
import jax.numpy as jnp

from .io import InputError, read_json_input

Range = tuple[float, bool, float, bool]
"""(low, low_inclusive, high, high_inclusive)."""

POSITIVE: Range = (0.0, False, math.inf, False)

METADATA_KEY = "certificate"
"""The one key of a parameters JSON that is not a parameter: an object of information written with them
(SFFTAC's certified bounds, see `sfftac_jax.bounds.gains_with_certificate`), ignored on reading, since the
bounds are recomputed from the gains wherever they are reported."""


class GainsError(ValueError):
    """A gains file or value that cannot be used; the message names the key and its range."""


def keys(cls: type[eqx.Module]) -> tuple[str, ...]:
    """The parameter keys of a parameter class, in field order."""
    return tuple(f.name for f in fields(cls))


def range_text(r: Range) -> str:
    """A range in interval notation, e.g. '(0, 1)' or '[1, inf)'."""
    lo, lo_in, hi, hi_in = r
    return f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


def check_ranges(params: eqx.Module, admissible: dict[str, Range]) -> eqx.Module:
    """Raise GainsError naming the first key that is not a finite scalar inside its range; return `params`."""
    for key in keys(type(params)):
        arr = jnp.asarray(getattr(params, key))
        if arr.shape != ():
            raise GainsError(f"gain {key!r} must be a scalar, got shape {arr.shape}")
        x = float(arr)
        r = admissible.get(key, POSITIVE)
        lo, lo_in, hi, hi_in = r
        ok = math.isfinite(x) and (x >= lo if lo_in else x > lo) and (x <= hi if hi_in else x < hi)
        if not ok:
            raise GainsError(f"gain {key!r} = {x!r} is outside its admissible range {range_text(r)}")
    return params


def values_from_dict(cls: type[eqx.Module], data: dict, source: str) -> dict[str, float]:
    """The keys of `data` as floats, checked to be keys of `cls` and numbers (the metadata key dropped)."""
    if not isinstance(data, dict):
        raise GainsError(f"{source}: expected a JSON object of gains, got {type(data).__name__}")
    if METADATA_KEY in data:
        if not isinstance(data[METADATA_KEY], dict):
            raise GainsError(f"{source}: {METADATA_KEY!r} must be a JSON object (information, not a gain)")
        data = {k: v for k, v in data.items() if k != METADATA_KEY}
    known = keys(cls)
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise GainsError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; known keys: {' '.join(known)}")
    values = {}
    for key, value in data.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise GainsError(f"{source}: gain {key!r} must be a number, got {_short(value)}")
        try:
            values[key] = float(value)
        except OverflowError:  # an integer beyond float64 (400 digits)
            raise GainsError(f"{source}: gain {key!r} is an integer too large for a float64 "
                             f"({value.bit_length()} bits)") from None
    return values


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


def read_json(path: str | os.PathLike, what: str = "gains file"):
    """The JSON value in `path`; every way it can fail is a GainsError naming the file."""
    try:  # regular files only, size-capped, a UTF-8 byte-order mark accepted (sfftac_jax.io)
        return read_json_input(path, what, object_pairs_hook=_no_duplicates)
    except InputError as e:
        raise GainsError(str(e)) from None
    except _DuplicateKey as e:
        raise GainsError(f"{what} {str(path)!r}: key {e.args[0]!r} is given more than once") from None
    except RecursionError:
        raise GainsError(f"{what} {str(path)!r} is nested too deeply to be a gains object") from None
    except json.JSONDecodeError as e:
        raise GainsError(f"{what} {str(path)!r} is not valid JSON: {e}") from None
    except ValueError as e:  # an integer of more than 4300 digits (Python's int-to-str limit)
        raise GainsError(f"{what} {str(path)!r} cannot be read as JSON: {e}") from None


def to_dict(params: eqx.Module) -> dict:
    """All keys of the parameters JSON, as Python floats (a per-joint leaf, such as a robot's u_max, as a list)."""
    out = {}
    for key in keys(type(params)):
        value = jnp.asarray(getattr(params, key))
        out[key] = float(value) if value.ndim == 0 else [float(x) for x in value.ravel()]
    return out


def as_arrays(params: eqx.Module) -> eqx.Module:
    """The same parameters with every field a float64 array (traced, not baked in, by jit)."""
    return type(params)(**{k: jnp.asarray(getattr(params, k), dtype=jnp.float64) for k in keys(type(params))})
