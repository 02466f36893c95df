"""The tuner's checkpoint: everything a resumed run needs to continue exactly, in one atomic file of data.

DIR/checkpoint.npz holds data only and is read with allow_pickle=False, so that a checkpoint received
from someone else cannot run code. Its member `state_json` is UTF-8 JSON (as uint8) with the format,
the version and the state: config (every option that changes the result), the last completed
iteration, theta, the optimiser's state (`tuning.methods`: Adam's optax leaves by their tree path;
CMA-ES's seed, start and every generation's candidates and told costs, which a fresh strategy
replays; random search's start and PCG64 state), the best-so-far point, the history rows and the
wall seconds spent. Every array of the state is a member of its own, named by its place in the
state (e.g. `opt_state/[1][0].mu`), and stands in the JSON as {"__array__": NAME}; a dict with
integer keys (the tracking traces by case) as {"__int_keys__": {...}}. Floats are written with
repr, so they come back bit for bit. The training batch of iteration k is drawn from
fold_in(PRNGKey(seed), k), so the random state is the iteration number.

Version 1 was a Python pickle, checkpoint.pkl: it is refused without being read.
"""

import json
from pathlib import Path

import numpy as np

from sfftac_jax.io import InputError, atomic_path, load_npz, shown

FORMAT = "sfftac-jax tuning checkpoint"
VERSION = 2
FILENAME = "checkpoint.npz"
OLD_FILENAME = "checkpoint.pkl"
"""The pickle of version 1, which loading would execute: never opened."""
JSON_MEMBER = "state_json"
ARRAY, INT_KEYS = "__array__", "__int_keys__"

STATE_KEYS = ("config", "iteration", "theta", "opt_state", "before", "best", "history", "rollouts", "wall_s")
POINT_KEYS = ("cost", "stats", "settle", "ise", "traces")
"""The keys of state["before"] and state["best"] (an evaluation of a gains point); best adds iteration, gains."""


class CheckpointError(ValueError):
    """A --resume folder that is not a checkpoint of this tuner or belongs to another configuration."""


def save(out: Path, state: dict) -> None:
    """Write state (see module docstring) as out/checkpoint.npz, atomically. TypeError if the state
    holds anything but dicts, lists, numbers, strings, None and numeric arrays."""
    arrays = {}
    tree = _encode(state, (), arrays)
    text = json.dumps({"format": FORMAT, "version": VERSION, "state": tree})  # NaN, inf: JSON5-style tokens
    with atomic_path(Path(out) / FILENAME) as tmp, open(tmp, "wb") as f:
        np.savez(f, **{JSON_MEMBER: np.frombuffer(text.encode("utf-8"), np.uint8)}, **arrays)


def load(folder: Path, config: dict, method=None, theta0: np.ndarray | None = None, columns=None) -> dict:
    """The checkpoint in folder; CheckpointError (one line) if there is none, if it cannot be read, if
    a key is missing, if its config differs from config, or if its theta and optimiser state do not
    fit `method` (a `tuning.methods` optimiser) started from theta0. `columns`: the history's."""
    where = f"--resume {str(folder)!r}"
    path = Path(folder) / FILENAME
    try:
        present, old = path.is_file(), (Path(folder) / OLD_FILENAME).exists()
    except OSError as e:  # a folder that cannot be searched, a name too long
        raise CheckpointError(f"{where} cannot be read: {e.strerror or e}") from None
    if not present:
        if old:
            raise CheckpointError(
                f"{where}: {OLD_FILENAME} is a checkpoint of an older tuner, a Python pickle, which can run code "
                "when loaded, so it is not read; start a new run"
            )
        raise CheckpointError(f"{where}: not a tuning checkpoint (no {FILENAME} in it)")
    try:
        doc, arrays = _read(path)
        state = _decode(doc.get("state"), arrays) if isinstance(doc, dict) else None
    except CheckpointError as e:
        raise CheckpointError(f"{where}: {FILENAME} {e}") from None
    except Exception as e:  # nothing here runs code (no pickle): any failure means "not our checkpoint"
        why = " ".join(f"{type(e).__name__}: {e}".split())  # one line
        raise CheckpointError(f"{where}: {FILENAME} cannot be read ({why})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{where}: {FILENAME} is not a checkpoint of this tuner ({FORMAT})")
    if doc.get("version") != VERSION:
        raise CheckpointError(f"{where}: {FILENAME} has version {doc.get('version')!r}; this tuner reads {VERSION}")
    try:
        _check_state(state, columns)
    except ValueError as e:
        raise CheckpointError(f"{where}: {FILENAME} is not a complete checkpoint: {e}") from None
    # Compare through the same JSON round trip, so that a tuple in config equals the list stored.
    stored, now = state["config"], _decode(json.loads(json.dumps(_encode(config, (), {}))), {})
    differ = sorted(k for k in set(stored) | set(now) if stored.get(k) != now.get(k))
    if differ:
        details = "; ".join(f"{k}: checkpoint {stored.get(k)!r}, now {now.get(k)!r}" for k in differ)
        raise CheckpointError(
            f"{where} belongs to another configuration ({details}); "
            "pass the same options as the run that wrote it (only --iters may change)"
        )
    if theta0 is not None:
        theta = state["theta"]
        if theta.shape != np.shape(theta0) or theta.dtype != np.float64:
            raise CheckpointError(f"{where}: theta has shape {theta.shape} ({theta.dtype}), not {np.shape(theta0)}")
    if method is not None:
        try:
            method.check_state(state["opt_state"], state["theta"] if theta0 is None else theta0)
        except ValueError as e:
            raise CheckpointError(f"{where}: the optimiser state does not fit --method: {e}") from None
    return state


def _read(path: Path) -> tuple:
    """(the JSON document, {name: array}) of a checkpoint file, loaded without pickle."""
    try:  # no pickle, a regular file, every member's header checked before it is read (sfftac_jax.io)
        arrays = load_npz(path, FILENAME)
    except InputError as e:
        raise CheckpointError(f"cannot be read ({str(e).removeprefix(f'{FILENAME} {shown(path)} ')})") from None
    if JSON_MEMBER not in arrays:
        raise CheckpointError(f"has no {JSON_MEMBER}: not a checkpoint of this tuner ({FORMAT})")
    raw = arrays.pop(JSON_MEMBER)
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise CheckpointError(f"{JSON_MEMBER} is not UTF-8 bytes")
    return json.loads(raw.tobytes().decode("utf-8")), arrays


def _encode(obj, path: tuple, arrays: dict):
    """obj as JSON values, its arrays moved into `arrays` under their path."""
    if isinstance(obj, dict):
        if all(isinstance(k, str) for k in obj):
            if {ARRAY, INT_KEYS} & set(obj):
                raise TypeError(f"checkpoint: {'/'.join(path)} uses a reserved key")
            return {k: _encode(v, (*path, k), arrays) for k, v in obj.items()}
        if all(isinstance(k, int) and not isinstance(k, bool) for k in obj):
            return {INT_KEYS: {str(k): _encode(v, (*path, str(k)), arrays) for k, v in obj.items()}}
        raise TypeError(f"checkpoint: {'/'.join(path)} has keys that are neither all strings nor all integers")
    if type(obj) in (list, tuple):  # not a NamedTuple: it would come back as a plain list
        return [_encode(v, (*path, str(i)), arrays) for i, v in enumerate(obj)]
    # Scalars as plain Python values (np.float64 is a float: float() keeps it bit for bit).
    if obj is None or isinstance(obj, str):
        return None if obj is None else str(obj)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj)
    if hasattr(obj, "__array__"):  # NumPy and JAX arrays
        arr = np.asarray(obj)
        if arr.dtype.kind not in "biufc":
            raise TypeError(f"checkpoint: {'/'.join(path)} is an array of {arr.dtype}, not numbers")
        name = "/".join(path)
        arrays[name] = arr
        return {ARRAY: name}
    raise TypeError(f"checkpoint: {'/'.join(path)} is a {type(obj).__name__}, not data")


def _decode(obj, arrays: dict):
    """The inverse of _encode."""
    if isinstance(obj, dict):
        if set(obj) == {ARRAY}:
            name = obj[ARRAY]
            if not isinstance(name, str) or name not in arrays:
                raise CheckpointError(f"names an array {name!r} that it does not hold")
            return arrays[name]
        if set(obj) == {INT_KEYS} and isinstance(obj[INT_KEYS], dict):
            return {int(k): _decode(v, arrays) for k, v in obj[INT_KEYS].items()}
        return {k: _decode(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v, arrays) for v in obj]
    return obj


def _check_state(state, columns) -> None:
    """ValueError naming the first key that is missing or of the wrong kind (a checkpoint edited by
    hand or damaged), so that resume fails here in one line rather than later with a KeyError."""

    def need(d: dict, keys, where: str) -> None:
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"{where} has no {', '.join(missing)}")

    def kind(value, types, what: str):
        if isinstance(value, bool) or not isinstance(value, types):  # True is an int, not a count
            raise ValueError(f"{what} is a {type(value).__name__}")
        return value

    kind(state, dict, "the state")
    need(state, STATE_KEYS, "the state")
    kind(state["config"], dict, "config")
    if kind(state["iteration"], int, "iteration") < 0 or kind(state["rollouts"], int, "rollouts") < 0:
        raise ValueError("iteration and rollouts must be >= 0")
    kind(state["wall_s"], (int, float), "wall_s")
    theta = kind(state["theta"], np.ndarray, "theta")
    if theta.ndim != 1:
        raise ValueError(f"theta has shape {theta.shape}")
    kind(state["opt_state"], dict, "opt_state")
    for name in ("before", "best"):
        point = kind(state[name], dict, name)
        need(point, POINT_KEYS + (("iteration", "gains") if name == "best" else ()), name)
        for key in ("stats", "settle", "ise", "traces"):
            kind(point[key], dict, f"{name}/{key}")
            sets = sorted(state["before"]["stats"])
            if key != "traces" and sorted(point[key]) != sets:
                raise ValueError(f"{name}/{key} covers the sets {sorted(point[key])}, not {sets}")
    kind(state["best"]["gains"], dict, "best/gains")
    history = kind(state["history"], list, "history")
    if len(history) != state["iteration"] + 1:
        raise ValueError(f"history has {len(history)} rows for iteration {state['iteration']}")
    for i, row in enumerate(history):
        need(kind(row, dict, f"history row {i}"), columns or ("iteration",), f"history row {i}")
