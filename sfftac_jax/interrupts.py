"""One signal policy for every command line: SIGINT (Ctrl-C) and SIGTERM (kill, a cluster's pre-emption, a CI
timeout) stop the run at any moment, compilation included.

A stop runs the callbacks the run registered (`on_stop`: the tuner writes its checkpoint there), removes every
partial output and the folder lock (`sfftac_jax.io.abandon`), prints one line and exits with 128 + the signal's
number: 130 for SIGINT, 143 for SIGTERM. The process ends with os._exit, without unwinding: a KeyboardInterrupt
raised at an arbitrary bytecode can land inside a Python callback that XLA's C++ calls during tracing or
compilation, where it aborted the process ('FATAL: exception not rethrown') or crashed it (a segmentation fault).

Two paths reach the stop, whichever comes first: the Python-level handler, which runs in the main thread at its
next bytecode, and a watcher thread woken through signal.set_wakeup_fd, which takes over when the main thread
has not reacted within WATCHER_GRACE_S (a compile of tens of seconds in C++ with the GIL released). A stop that
arrives while outputs are being renamed into place (`deferred`) waits until the set is complete, so that a
command's files appear together or not at all.

Only the command lines install this (`install_for_entry_points`, called when the package is first imported);
in-process callers (the tests, a notebook) keep Python's KeyboardInterrupt.
This module imports nothing of the project's at load time, so that an entry point can install it before JAX.
"""

import os
import signal
import sys
import threading
import time
from contextlib import contextmanager

WATCHER_GRACE_S = 0.5
"""How long the watcher thread leaves the main thread to run the handler itself before stopping the run."""

MESSAGES = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated (SIGTERM)"}

_state = threading.Condition()  # an RLock inside: the handler may run in the main thread while it holds it
_depth = 0  # nesting of `deferred`
_pending: int | None = None  # the signal received, once one is
_stopping: int | None = None  # the thread that runs the stop
_callbacks: list = []
_installed = False


def received() -> int | None:
    """The signal that asked this run to stop, or None."""
    return _pending


def exit_code(signum: int) -> int:
    return 128 + int(signum)


@contextmanager
def on_stop(callback):
    """Run callback() first when a signal stops the run inside this block (e.g. write a checkpoint)."""
    _callbacks.append(callback)
    try:
        yield
    finally:
        _callbacks.remove(callback)


@contextmanager
def deferred():
    """A block that a signal does not cut short: a stop asked for inside it happens when it ends."""
    global _depth
    with _state:
        _depth += 1
    try:
        yield
    finally:
        with _state:
            _depth -= 1
            signum = _pending if _depth == 0 else None
            _state.notify_all()
        if signum is not None and _installed:
            stop(signum)


def stop(signum: int) -> None:
    """Run the stop callbacks, remove the partial outputs and the locks, say why, exit 128 + signum. Called once;
    a second call from another thread waits for the process to end, from the stopping thread returns."""
    global _stopping
    with _state:
        if _stopping is not None:
            if _stopping == threading.get_ident():
                return  # a second Ctrl-C while this thread cleans up: let the cleanup finish
            wait = True
        else:
            _stopping, wait = threading.get_ident(), False
    if wait:
        while True:  # the stopping thread ends the process
            time.sleep(60)
    try:
        for callback in reversed(list(_callbacks)):
            try:
                callback()
            except BaseException as e:  # noqa: BLE001 - the exit below must happen whatever a callback does
                print(f"error: while stopping: {' '.join(str(e).split()) or type(e).__name__}", file=sys.stderr)
        from . import io

        io.abandon()
        print(MESSAGES.get(signum, f"stopped by signal {signum}"), file=sys.stderr)
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except BaseException:  # noqa: BLE001, S110 - a closed stream must not keep the process alive
                pass
        os._exit(exit_code(signum))


def _asked(signum: int, in_main: bool) -> None:
    global _pending
    with _state:
        if _pending is None:
            _pending = signum
        if _depth:
            if in_main:
                return  # `deferred` stops the run when its block ends
            _state.wait_for(lambda: _depth == 0)
    stop(signum)


def _handler(signum, frame) -> None:
    _asked(signum, in_main=True)


def _watch(fd: int) -> None:
    while True:
        try:
            data = os.read(fd, 1)
        except InterruptedError:
            continue
        except OSError:
            return
        if not data:
            return
        signum = data[0]
        deadline = time.monotonic() + WATCHER_GRACE_S
        while _stopping is None and time.monotonic() < deadline:
            time.sleep(0.02)
        if _stopping is None:
            _asked(signum, in_main=False)


def install() -> None:
    """Route SIGINT and SIGTERM to `stop` for the rest of the process (call it first thing in an entry point)."""
    global _installed
    if _installed or threading.current_thread() is not threading.main_thread():
        return
    r, w = os.pipe()
    os.set_blocking(w, False)
    for fd in (r, w):
        os.set_inheritable(fd, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    for signum in MESSAGES:
        signal.signal(signum, _handler)
    threading.Thread(target=_watch, args=(r,), name="sfftac-jax-signals", daemon=True).start()
    _installed = True


ENTRY_PACKAGES = ("sfftac_jax", "tuning", "benchmarks")
"""`python -m NAME` of a module in these packages is a command line of the project."""


def install_for_entry_points() -> None:
    """`install` if this process is `python -m` of one of the project's modules: the package is being located
    for `python -m sfftac_jax` (sys.argv[0] is then '-m'), or __main__ is such a module."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    name = getattr(spec, "name", "") or ""
    if sys.argv[:1] == ["-m"] or name.split(".")[0] in ENTRY_PACKAGES:
        install()
