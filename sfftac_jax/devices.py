"""One XLA device per CPU core, set before JAX starts (so sharding can use every core)."""

import os
import sys


def use_all_cpu_cores() -> None:
    """Add --xla_force_host_platform_device_count=<cores> to XLA_FLAGS unless the user set it.

    Has no effect once JAX has initialised its backends, and none on a GPU (which uses its own
    devices); call it first thing in an entry point.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return
    if "jax" in sys.modules:
        import jax._src.xla_bridge as xb

        if xb.backends_are_initialized():
            return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cores}".strip()
