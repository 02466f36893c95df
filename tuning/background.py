"""Work that does not wait for the work before it, run in a background thread.

Why: XLA compiles a program on one core, and most of a tuner run's first minutes on an arm such as the PUMA
560 are compiles (docs/robots.md). A computation whose inputs are known early (the first training step, the
baseline controller's held-out scores) can start in a thread while the main thread goes on, so that its compile
runs on the other core. JAX traces, compiles and runs from any thread; a result is the same whichever thread
computed it, since every computation here is a pure function of its inputs.

The thread is a daemon: a run that fails or is interrupted exits without waiting for a compile still under
way. `Future.result()` returns the value or raises the exception the work raised.
"""

import threading
from collections.abc import Callable
from concurrent.futures import Future


def in_background(work: Callable[[], object]) -> Future:
    """Start work() in a daemon thread; its Future."""
    future: Future = Future()

    def run():
        if not future.set_running_or_notify_cancel():
            return
        try:
            future.set_result(work())
        except BaseException as e:  # noqa: BLE001 -- handed to the caller of result()
            future.set_exception(e)

    threading.Thread(target=run, name="tuning-background", daemon=True).start()
    return future
