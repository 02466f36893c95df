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


MJX_FLAG = "--xla_cpu_use_fusion_emitters=false"
"""XLA's CPU option under which MJX programs run: a vmapped MuJoCo rollout of the Panda 43 us per state and step
with it, 26 ms without (sfftac_jax/mujoco_plant.py has the measurement)."""


def prefer_mjx_compiles(argv: list[str]) -> None:
    """Add MJX_FLAG to XLA_FLAGS when the command line asks for the MuJoCo plant (--plant mujoco), unless the user
    set the option; like `use_all_cpu_cores`, before JAX starts. Other runs keep XLA's defaults, with which their
    numbers were measured."""
    wants = any(a == "--plant=mujoco" for a in argv) or any(
        a == "--plant" and b == "mujoco" for a, b in zip(argv, argv[1:], strict=False))
    flags = os.environ.get("XLA_FLAGS", "")
    if wants and "xla_cpu_use_fusion_emitters" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {MJX_FLAG}".strip()
