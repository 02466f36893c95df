"""Files in and out: every input file is opened here (`open_input`), every output is written atomically.

Input: `open_input` opens regular files only (a FIFO would block forever, /dev/zero read without end) and refuses
one larger than its kind's cap; `read_json_input` accepts a UTF-8 byte-order mark (what several Windows editors
write); `load_npy` and `load_npz` read each array's header first and refuse one that claims more data than the
file holds, before anything is allocated (a 100-byte .npy can claim shape (10^12, 4)). Every failure is an
InputError (a ValueError) of one line naming the file.

Output: an output folder (`prepare_out_dir`) is held by one run at a time: the run takes an exclusive lock on
DIR/.sfftac-jax.lock, and a second run into the same folder is refused instead of silently replacing the first
one's files. A command's outputs are written as one set (`output_set`): into a hidden staging folder inside
DIR, renamed into DIR only once every file is complete, so that a full disk or an interrupt leaves none of them.
Each file is written to a temporary name first (`atomic_path`: `.NAME.tmpXXXXXXXX`, never with NAME's suffix,
so that a leftover is not mistaken for an output) and renamed. The lock file lists the staging folders and
temporaries its run made: a run killed by SIGKILL (which cannot be caught) leaves them, and the next run that
takes the folder deletes exactly those, never a file of the user's that merely looks like one. Files get the
mode of any file the user creates: 0o666 less the umask.
"""

import atexit
import fcntl
import json
import math
import os
import re
import shutil
import stat
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import interrupts

LOCK_NAME = ".sfftac-jax.lock"
"""The lock file of a held output folder; removed when the run ends."""

TEMPORARY = re.compile(r"\..+\.tmp[a-z0-9_]{8}")
"""Names of `atomic_path`'s temporaries: '.' + NAME + '.tmp' + mkstemp's 8 random characters."""

STAGING_PREFIX = ".sfftac-jax.staging-"
STAGING = re.compile(re.escape(STAGING_PREFIX) + r"[a-z0-9_]{8}")
"""Names of `output_set`'s staging folders."""

JSON_MAX_BYTES = 16 * 2**20
"""Largest JSON input (a gains file is under 1 KiB)."""
ARRAY_MAX_BYTES = 4 * 2**30
"""Largest .npy / .npz input, and largest sum of an .npz's members."""
TEXT_MAX_BYTES = 64 * 2**20
"""Largest text input other than JSON (a robot description)."""
SHOWN_PATH = 160
"""Paths longer than this are shortened in messages, so that an error stays one readable line."""


class OutputError(OSError):
    """An output folder that cannot be created or written, or that another run holds."""


class InputError(ValueError):
    """An input file that cannot be opened or read as what it should be."""


def shown(path) -> str:
    """repr of a path for a one-line message, its middle cut if it is very long (a 5000-character --out)."""
    text = os.fspath(path)
    if len(text) > SHOWN_PATH:
        text = f"{text[:100]}...{text[-50:]} ({len(text)} characters)"
    return repr(text)


def _why(e: OSError) -> str:
    return e.strerror or str(e)


# ---- input ----------------------------------------------------------------------------------------------------


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a plain file"


def open_input(path: str | os.PathLike, what: str, max_bytes: int):
    """`path` opened for binary reading, if it is a regular file of at most max_bytes; InputError otherwise.
    The open does not block: a FIFO without a writer is refused, not waited on."""
    name = f"{what} {shown(path)}"
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise InputError(f"{name} does not exist") from None
    except OSError as e:
        raise InputError(f"{name} cannot be opened: {_why(e)}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{name} is {_kind(st.st_mode)}, not a regular file")
        if st.st_size > max_bytes:
            raise InputError(f"{name} holds {st.st_size} bytes, more than the {max_bytes} accepted for it")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_input(path: str | os.PathLike, what: str, max_bytes: int = TEXT_MAX_BYTES) -> bytes:
    """The bytes of a regular file of at most max_bytes (see `open_input`)."""
    with open_input(path, what, max_bytes) as f:
        try:
            data = f.read(max_bytes + 1)
        except OSError as e:
            raise InputError(f"{what} {shown(path)} cannot be read: {_why(e)}") from None
    if len(data) > max_bytes:  # it grew while being read
        raise InputError(f"{what} {shown(path)} holds more than the {max_bytes} bytes accepted for it")
    return data


def read_json_input(path: str | os.PathLike, what: str, **json_options):
    """The JSON value of a regular file (UTF-8, a byte-order mark accepted). InputError if the file cannot be
    read or decoded; json's own errors (JSONDecodeError, RecursionError, ValueError) are left to the caller."""
    data = read_input(path, what, JSON_MAX_BYTES)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"{what} {shown(path)} is not UTF-8 text ({e.reason} at byte {e.start})") from None
    return json.loads(text, **json_options)


def _checked_header(fp, available: int, name: str):
    """(shape, dtype, fortran_order) of the .npy header at fp, after checking that the data it announces fits
    in the `available` bytes of the file (from the header's start) and holds no Python objects."""
    start = fp.tell()
    version = np.lib.format.read_magic(fp)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
    else:
        raise ValueError(f"{name}: .npy format version {version} is not read")
    if dtype.hasobject:
        raise ValueError(f"{name} holds Python objects, which are not loaded (allow_pickle=False)")
    claimed = math.prod(int(s) for s in shape) * dtype.itemsize  # Python ints: no overflow
    left = available - (fp.tell() - start)
    if claimed > left:
        raise ValueError(f"{name}: its header announces shape {tuple(shape)} of {dtype} ({claimed} bytes) "
                         f"but the file holds {max(left, 0)} bytes of data")
    return shape, dtype, fortran


def load_npy(path: str | os.PathLike, what: str, max_bytes: int = ARRAY_MAX_BYTES) -> np.ndarray:
    """The array of a .npy file, without pickle, its header checked before anything is allocated. InputError
    (one line) if it is not a regular file within max_bytes or not a readable .npy; an .npz names itself."""
    name = f"{what} {shown(path)}"
    with open_input(path, what, max_bytes) as f:
        size = os.fstat(f.fileno()).st_size
        try:
            if f.read(4) == b"PK\x03\x04":
                raise InputError(f"{name} holds several arrays (an .npz?); give one .npy array")
            f.seek(0)
            _checked_header(f, size, name)
            f.seek(0)
            return np.lib.format.read_array(f, allow_pickle=False)
        except InputError:
            raise
        except (OSError, ValueError, EOFError) as e:
            raise InputError(f"{name} is not a readable .npy array ({' '.join(str(e).split())})") from None


def load_npz(path: str | os.PathLike, what: str, max_bytes: int = ARRAY_MAX_BYTES) -> dict[str, np.ndarray]:
    """{member name: array} of an .npz archive (np.savez's), without pickle, every member's header checked
    against its stored size before it is read, and the members' sum within max_bytes. InputError (one line)."""
    name = f"{what} {shown(path)}"
    with open_input(path, what, max_bytes) as f:
        try:
            with zipfile.ZipFile(f) as z:
                infos = [i for i in z.infolist() if not i.is_dir()]
                if sum(i.file_size for i in infos) > max_bytes:
                    raise InputError(f"{name} unpacks to more than the {max_bytes} bytes accepted for it")
                arrays = {}
                for info in infos:
                    key = info.filename.removesuffix(".npy")
                    with z.open(info) as member:
                        _checked_header(member, info.file_size, f"{name} member {key!r}")
                    with z.open(info) as member:
                        arrays[key] = np.lib.format.read_array(member, allow_pickle=False)
                return arrays
        except InputError:
            raise
        except zipfile.BadZipFile:
            raise InputError(f"{name} is not a readable .npz archive (a single .npy array, or another kind of file)"
                             ) from None
        except (OSError, ValueError, EOFError, RuntimeError, NotImplementedError) as e:
            raise InputError(f"{name} is not a readable .npz archive ({' '.join(str(e).split())})") from None


# ---- output ---------------------------------------------------------------------------------------------------


class _Held(NamedTuple):
    lock: Path | None  # None: a folder shared by design (lock=False), not locked
    fd: int
    created: list[Path]  # the folders this run created for it, deepest first
    pid: int  # a forked child inherits _HELD, but the lock is its parent's to release


_HELD: dict[Path, _Held] = {}
"""The output folders this process holds, by resolved path."""
_LIVE: set[Path] = set()
"""Staging folders and temporaries being written now: what an interrupt removes."""
_CREATED: list[Path] = []
"""Files this run created (not replaced) by `atomic_path` outside a staging folder (the tuner's)."""


def prepare_out_dir(path: str | os.PathLike, lock: bool = True) -> Path:
    """Create `path` if needed and check that it is writable, before any work is done; with `lock`
    (the default) also take the folder for this run, refuse it if another run holds it, and delete
    the staging folders and temporaries a killed run left there (those its lock file lists). OutputError
    (one line naming the folder) on an empty name, a name too long, a folder that cannot be created,
    searched or written, or one in use. `release_out_dirs` (called by every command line when it
    ends, and at exit) lets the folder go and removes the folders created here if they are still
    empty, so that a command that fails leaves no empty folder behind. A folder this process
    already holds is returned as it is. `lock=False` is for a folder shared by design, such as
    benchmarks/results."""
    if os.fspath(path) == "":
        # Path("") is the current folder: every output would land there, mixed with the user's files.
        raise OutputError("the output folder name is empty: name a folder, e.g. --out out/run")
    out = Path(path)
    created: list[Path] = []
    try:
        if out.resolve() in _HELD:
            return out
        created = [p for p in (out, *out.parents) if not p.exists()]
        out.mkdir(parents=True, exist_ok=True)
        if not out.is_dir():
            raise OutputError(f"output folder {shown(out)} is a file, not a folder")
        if not lock:
            with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
                pass
            _HELD[out.resolve()] = _Held(None, -1, created, os.getpid())
            return out
        held = _lock(out, created)
    except OSError as e:
        _remove_empty(created)
        if isinstance(e, OutputError):
            raise
        raise OutputError(f"output folder {shown(out)} cannot be used: {_why(e)}") from None
    _HELD[out.resolve()] = held
    return out


def _lock(out: Path, created: list[Path]) -> _Held:
    """An exclusive, non-blocking flock on out/LOCK_NAME; OutputError if another run holds it. The leftovers a
    killed holder listed in the file are deleted, and the file emptied for this run's list."""
    lock = out / LOCK_NAME
    for _ in range(10):
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(
                f"output folder {shown(out)} is in use by another run (it holds {LOCK_NAME}); "
                "wait for that run to end or choose another folder"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        # A run that ended between our open and our flock has unlinked the file we locked: the
        # lock is then on a dead file, so open the current one again.
        try:
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                _remove_leftovers(out, fd)
                return _Held(lock, fd, created, os.getpid())
        except FileNotFoundError:
            pass
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    raise OutputError(f"output folder {shown(out)}: cannot take {LOCK_NAME} (other runs keep replacing it)")


def _remove_leftovers(out: Path, fd: int) -> None:
    """Delete what the lock file lists (a killed run's staging folders and temporaries), then empty it."""
    listed = os.pread(fd, 1 << 20, 0).decode("utf-8", "replace").splitlines()
    for name in dict.fromkeys(listed):
        if not (STAGING.fullmatch(name) or TEMPORARY.fullmatch(name)) or "/" in name:
            continue  # not a name this project makes: never delete it
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        elif p.is_file() or p.is_symlink():
            p.unlink(missing_ok=True)
    os.ftruncate(fd, 0)


def _note(path: Path) -> None:
    """List `path` (a staging folder or temporary just made) in its folder's lock file, if this run holds it."""
    held = _HELD.get(path.parent.resolve())
    if held is not None and held.lock is not None and held.pid == os.getpid():
        os.lseek(held.fd, 0, os.SEEK_END)
        os.write(held.fd, f"{path.name}\n".encode())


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
        if held.lock is not None:
            held.lock.unlink(missing_ok=True)
            os.close(held.fd)
        _remove_empty(held.created)
    _CREATED.clear()


atexit.register(release_out_dirs)


def remove_created_files() -> None:
    """Delete the files this run created outside a staging folder (the tuner's, when it is stopped before
    it has a checkpoint to resume from): a file that existed before the run is never touched."""
    while _CREATED:
        _CREATED.pop().unlink(missing_ok=True)


def abandon() -> None:
    """What a stopped run leaves: remove every staging folder and temporary being written, then release the
    folders (their lock files, and the folders this run created if they are empty)."""
    for p in sorted(_LIVE, key=lambda p: len(p.parts), reverse=True):
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        except OSError:
            pass
    _LIVE.clear()
    release_out_dirs()


def _umask() -> int:
    """The process's umask (it can only be read by setting it, so set it back at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _staged(path: Path) -> bool:
    return STAGING.fullmatch(path.parent.name) is not None


@contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside `path` (named as `TEMPORARY`, without `path`'s suffix, so write
    to it with an explicit format); on success give it the user's file mode (mkstemp makes it 0600)
    and rename it onto `path`, else delete it. A write that fails (a full disk, a file-size limit, a name
    too long) is an OutputError of one line naming `path`."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp")
    except OSError as e:
        raise OutputError(f"cannot write {shown(path)}: {_why(e)}") from None
    os.close(fd)
    tmp = Path(tmp)
    _LIVE.add(tmp)
    try:
        _note(tmp)
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        new = not _staged(path) and not path.exists()
        os.replace(tmp, path)
        if new:
            _CREATED.append(path)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, OSError) and not isinstance(e, OutputError):
            final = path.parent.parent / path.name if _staged(path) else path  # the name the user will look for
            raise OutputError(f"cannot write {shown(final)}: {_why(e)}") from None
        raise
    finally:
        _LIVE.discard(tmp)


@contextmanager
def output_set(out: str | os.PathLike):
    """Yield a staging folder inside the output folder `out` (held by `prepare_out_dir`): write every output of
    the command there, under its final name. When the block ends without an error, every file is renamed into
    `out` (a signal waits for the last rename); on an error or an interrupt the staging folder is removed, and
    `out` holds none of them. Files of `out` with other names are never touched."""
    out = Path(out)
    try:
        stage = Path(tempfile.mkdtemp(dir=out, prefix=STAGING_PREFIX))
    except OSError as e:
        raise OutputError(f"output folder {shown(out)} cannot be written: {_why(e)}") from None
    _LIVE.add(stage)
    try:
        _note(stage)
        yield stage
        with interrupts.deferred():
            for p in sorted(stage.iterdir()):
                os.replace(p, out / p.name)
            stage.rmdir()
    except BaseException as e:
        shutil.rmtree(stage, ignore_errors=True)
        if isinstance(e, OSError) and not isinstance(e, OutputError):
            raise OutputError(f"output folder {shown(out)} cannot be written: {_why(e)}") from None
        raise
    finally:
        _LIVE.discard(stage)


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
