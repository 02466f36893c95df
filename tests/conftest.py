"""Test set-up, before JAX starts: two CPU devices (for the sharding tests), float64, and one XLA compilation
cache shared by the run's workers.

The suite's time is mostly XLA compiles, and many tests compile the same program (the same rollout from a
fresh closure, in another test or in the other pytest-xdist worker): JAX's persistent compilation cache
turns the repeats into file reads. It lives in a fresh folder per run (made by the first process, inherited
by the workers it spawns, removed when that process ends), so a run never reads another run's programs.
JAX does not cache a program with a host callback, and equinox's runtime checks (`eqx.error_if`, inside
every diffrax solve) are host callbacks unless EQX_ON_ERROR=nan, which turns a failed check into NaNs
instead of an exception. The project never relies on those exceptions (every solve has throw=False and
reports diffrax's result code), so the tests run the programs a user runs, less the callback.
"""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("EQX_ON_ERROR", "nan")
if "SFFTAC_TEST_XLA_CACHE" not in os.environ:
    os.environ["SFFTAC_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="sfftac-jax-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["SFFTAC_TEST_XLA_CACHE"], ignore_errors=True)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["SFFTAC_TEST_XLA_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
