"""Atomic output: every file is written to a temporary name in its folder, then renamed.

An output folder (`prepare_out_dir`) is held by one run at a time: the run takes an exclusive lock
on DIR/.sfftac-jax.lock, and a second run into the same folder is refused instead of silently
replacing the first one's files. A temporary file is named `.NAME.tmpXXXXXXXX` (never with NAME's
suffix, so that a leftover is not mistaken for an output): it is deleted when its write fails or is
interrupted, and the next run that takes the folder deletes any left by a run that was killed
(SIGKILL cannot be caught). Files get the mode of any file the user creates: 0o666 less the umask.
"""

import atexit
import fcntl
import json
import math
import os
import re
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np

LOCK_NAME = ".sfftac-jax.lock"
"""The lock file of a held output folder; removed when the run ends."""

TEMPORARY = re.compile(r"\..+\.tmp[a-z0-9_]{8}")
"""Names of `atomic_path`'s temporaries: '.' + NAME + '.tmp' + mkstemp's 8 random characters."""


class OutputError(OSError):
    """An output folder that cannot be created or written, or that another run holds."""


class _Held(NamedTuple):
    lock: Path
    fd: int
    created: list[Path]  # the folders this run created for it, deepest first
    pid: int  # a forked child inherits _HELD, but the lock is its parent's to release


_HELD: dict[Path, _Held] = {}
"""The output folders this process holds, by resolved path."""


def prepare_out_dir(path: str | os.PathLike, lock: bool = True) -> Path:
    """Create `path` if needed and check that it is writable, before any work is done; with `lock`
    (the default) also take the folder for this run, refuse it if another run holds it, and delete
    the temporaries a killed run left there. OutputError on an empty name, a folder that cannot be
    created or written, or one in use. `release_out_dirs` (called by every command line when it
    ends, and at exit) lets the folder go and removes the folders created here if they are still
    empty, so that a command that fails leaves no empty folder behind. A folder this process
    already holds is returned as it is. `lock=False` is for a folder shared by design, such as
    benchmarks/results."""
    if os.fspath(path) == "":
        # Path("") is the current folder: every output would land there, mixed with the user's files.
        raise OutputError("the output folder name is empty: name a folder, e.g. --out out/run")
    out = Path(path)
    if out.resolve() in _HELD:
        return out
    created = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        if not lock:
            with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
                pass
            return out
        held = _lock(out, created)
    except OSError as e:
        _remove_empty(created)
        if isinstance(e, OutputError):
            raise
        raise OutputError(f"output folder {str(out)!r} is not writable: {e.strerror or e}") from None
    _HELD[out.resolve()] = held
    for p in out.iterdir():
        if TEMPORARY.fullmatch(p.name) and p.is_file():
            p.unlink(missing_ok=True)  # we hold the folder: no other run is writing this one
    return out


def _lock(out: Path, created: list[Path]) -> _Held:
    """An exclusive, non-blocking flock on out/LOCK_NAME; OutputError if another run holds it."""
    lock = out / LOCK_NAME
    for _ in range(10):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(
                f"output folder {str(out)!r} is in use by another run (it holds {LOCK_NAME}); "
                "wait for that run to end or choose another folder"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        # A run that ended between our open and our flock has unlinked the file we locked: the
        # lock is then on a dead file, so open the current one again.
        try:
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                return _Held(lock, fd, created, os.getpid())
        except FileNotFoundError:
            pass
        os.close(fd)
    raise OutputError(f"output folder {str(out)!r}: cannot take {LOCK_NAME} (other runs keep replacing it)")


def _remove_empty(folders: list[Path]) -> None:
    """rmdir each folder (deepest first) until one is not empty."""
    for p in folders:
        try:
            p.rmdir()
        except OSError:
            break


def release_out_dirs() -> None:
    """Let go of every folder `prepare_out_dir` took in this process: delete its lock file (before
    unlocking, so no run can take a file that is about to vanish) and remove the folders it created
    if nothing was written in them."""
    while _HELD:
        _, held = _HELD.popitem()
        if held.pid != os.getpid():
            continue
        held.lock.unlink(missing_ok=True)
        os.close(held.fd)
        _remove_empty(held.created)


atexit.register(release_out_dirs)


def _umask() -> int:
    """The process's umask (it can only be read by setting it, so set it back at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside `path` (named as `TEMPORARY`, without `path`'s suffix, so write
    to it with an explicit format); on success give it the user's file mode (mkstemp makes it 0600)
    and rename it onto `path`, else delete it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def jsonable(obj):
    """Python/NumPy values as strict JSON: non-finite floats become null (documented per field)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def write_json(path: str | os.PathLike, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(jsonable(obj), indent=2, allow_nan=False) + "\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_npz(path: str | os.PathLike, **arrays) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> None:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
