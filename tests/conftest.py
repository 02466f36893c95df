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

Two XLA CPU options make the compiles themselves cheaper. The older (non-fusion) emitters are what
`montecarlo.CPU_COMPILER_OPTIONS` already gives every Monte-Carlo program; the LLVM passes XLA marks expensive
cost compile time that a short test rollout never earns back. The whole suite ran with both on 2026-12-24:
every test passed, in 1396 s of CPU against 1706 s without them (15.0 -> 13.4 min on two cores); the digital
tuner's, the robots' and the gradients' tests, interleaved: 382-399 s against 274-278 s. Backend optimisation
level 0 would save another ~10 % but changes the rounding (four tests that compare to round-off or to central
differences failed with it), so it is not used. A jaxlib that does not know one of the two options starts
without them (XLA aborts on an unknown flag).
"""

import atexit
import os
import shutil
import subprocess
import sys
import tempfile

DEVICES = "--xla_force_host_platform_device_count=2"
CHEAPER_COMPILES = "--xla_cpu_use_fusion_emitters=false --xla_llvm_disable_expensive_passes=true"


def _xla_knows(flags: str) -> bool:
    """Whether this jaxlib starts with `flags` in XLA_FLAGS: XLA aborts the process on a flag it does not know."""
    probe = [sys.executable, "-c", "import jax; jax.devices()"]
    return subprocess.run(probe, env={**os.environ, "XLA_FLAGS": flags}, capture_output=True).returncode == 0


if "XLA_FLAGS" not in os.environ:  # set once, by the first process; pytest-xdist's workers inherit it
    faster = f"{DEVICES} {CHEAPER_COMPILES}"
    os.environ["XLA_FLAGS"] = faster if _xla_knows(faster) else DEVICES
os.environ.setdefault("EQX_ON_ERROR", "nan")
if "SFFTAC_TEST_XLA_CACHE" not in os.environ:
    os.environ["SFFTAC_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="sfftac-jax-xla-cache-")
    atexit.register(shutil.rmtree, os.environ["SFFTAC_TEST_XLA_CACHE"], ignore_errors=True)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["SFFTAC_TEST_XLA_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# The hypothesis tests draw the same examples on every run (derandomize), so that whether a commit passes CI does
# not depend on the draw. HYPOTHESIS_PROFILE=explore draws new ones each run (a failing draw is kept in
# tests/.hypothesis and replayed first); that is how the quadratic_fraction edge in test_inequalities was found.
from hypothesis import settings  # noqa: E402

settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "deterministic"))
