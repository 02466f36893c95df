"""The tuner's checkpoint: everything a resumed run needs to continue exactly, in one atomic file.

DIR/checkpoint.pkl holds a dict: format, config (every option that changes the result), the last
completed iteration, theta, the optimiser state (optax state with NumPy leaves, or a pickled
cma.CMAEvolutionStrategy with NumPy's global random state, which cma draws from), the best-so-far
point, the history rows and the wall seconds spent. The training batch of iteration k is drawn
from fold_in(PRNGKey(seed), k), so the random state is the iteration number.

It is a Python pickle: load only checkpoints you wrote.
"""

import pickle
from pathlib import Path

from sfftac_jax.io import atomic_path

FORMAT = "sfftac-jax tuning checkpoint v1"
FILENAME = "checkpoint.pkl"


class CheckpointError(ValueError):
    """A --resume folder that is not a checkpoint of this tuner or belongs to another configuration."""


def save(out: Path, state: dict) -> None:
    """Write state (see module docstring) as out/checkpoint.pkl, atomically."""
    state = dict(state, format=FORMAT)
    with atomic_path(out / FILENAME) as tmp, open(tmp, "wb") as f:
        pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)


def load(folder: Path, config: dict) -> dict:
    """The checkpoint in folder; CheckpointError if there is none or its config differs from config."""
    path = Path(folder) / FILENAME
    if not path.is_file():
        raise CheckpointError(f"--resume {str(folder)!r}: not a tuning checkpoint (no {FILENAME} in it)")
    try:
        with open(path, "rb") as f:
            state = pickle.load(f)
    except Exception as e:  # any unpickling failure means "not our checkpoint"
        why = f"{type(e).__name__}: {e}"
        raise CheckpointError(f"--resume {str(folder)!r}: {FILENAME} cannot be read ({why})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"--resume {str(folder)!r}: {FILENAME} is not a checkpoint of this tuner ({FORMAT})")
    # A checkpoint written before --robot existed is a two-link run.
    stored = {"robot": "two-link", **state["config"]}
    differ = sorted(k for k in set(stored) | set(config) if stored.get(k) != config.get(k))
    if differ:
        details = "; ".join(f"{k}: checkpoint {stored.get(k)!r}, now {config.get(k)!r}" for k in differ)
        raise CheckpointError(
            f"--resume {str(folder)!r} belongs to another configuration ({details}); "
            "pass the same options as the run that wrote it (only --iters may change)"
        )
    return state
