"""What every benchmark shares: the machine description, timing, the project's batched rollout, tables, JSON.

Each benchmark script calls `sfftac_jax.devices.use_all_cpu_cores()` before it imports JAX (through
this module), so that `jax.devices()` holds one CPU device per core.
"""

import argparse
import dataclasses
import datetime
import functools
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from sfftac_jax.devices import use_all_cpu_cores

use_all_cpu_cores()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from sfftac_jax.cli import positive_float, positive_int, run_reporting_errors, seed_int  # noqa: E402
from sfftac_jax.closed_loop import ClosedLoop  # noqa: E402
from sfftac_jax.io import OutputError, prepare_out_dir, shown, write_json  # noqa: E402
from sfftac_jax.reference import PaperReference  # noqa: E402
from sfftac_jax.simulate import SAVE_DT, SOLVERS, SolverConfig, save_grid  # noqa: E402

RESULTS_DIR = Path(__file__).parent / "results"
"""Default folder of the JSON files (one per benchmark)."""


def machine_info() -> dict:
    """The machine, the core count, JAX's devices, the library versions and the date (for every JSON)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    versions = {"python": platform.python_version()}
    for mod in ("jax", "jaxlib", "diffrax", "equinox", "numpy", "scipy", "numba", "optax", "casadi"):
        try:
            versions[mod] = __import__(mod).__version__
        except ImportError:
            versions[mod] = None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": cores,
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "jax_backend": jax.default_backend(),
        "jax_devices": len(jax.devices()),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": versions,
        "argv": sys.argv,
    }


def block(tree):
    """Wait for every array in `tree` (JAX dispatches asynchronously)."""
    return jax.block_until_ready(tree)


def timed(fn: Callable[[], object], repeats: int, budget_s: float = float("inf")) -> tuple[list[float], object]:
    """Wall seconds of `repeats` calls of fn (stopping early, after at least one, once `budget_s` is spent)."""
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = block(fn())
        times.append(time.perf_counter() - start)
        if sum(times) > budget_s:
            break
    return times, out


PI = {"pcoeff": 0.4, "icoeff": 0.3}
"""PI step-size control (diffrax's suggestion for mildly stiff problems): measured to cut the rejected
Tsit5 steps of a rollout from ~20% to ~4% at the same tolerances (benchmarks/RESULTS.md). STIFF's own control until
2026-12-24 (it has a damped I control since, `sfftac_jax.simulate.STIFF`), so `--pi` with `--project-solvers stiff`
or `validate_tier` runs that earlier tier."""


def refuse_for_fixed_step(parser: argparse.ArgumentParser, tier: str, flag: str, given) -> None:
    """A tolerance or a step-size controller (--pi) for a fixed-step tier (fast) would be ignored by
    solver_from_args: refuse it (exit 2) before any work."""
    if given and not SOLVERS[tier].adaptive:
        parser.error(f"{flag}: the {tier} tier has a fixed step (no tolerance, no step-size control)")


def solver_from_args(name: str, rtol: float | None = None, dt: float | None = None, pi: bool = False) -> SolverConfig:
    """ACCURATE or FAST, with its tolerance (adaptive: rtol = atol) or step (fixed) optionally overridden, and
    optionally the PI step-size controller instead of the I controller."""
    base = SOLVERS[name]
    if base.adaptive:
        tol = {} if rtol is None else {"rtol": rtol, "atol": rtol}
        return dataclasses.replace(base, **tol, **(PI if pi else {}))
    if dt is not None:
        return SolverConfig(solver=base.solver, dt=dt, max_steps=max(base.max_steps, int(20.0 / dt)))
    return base


def rollouts(engine: str, loop: ClosedLoop, x0s, t1: float, solver: SolverConfig, n_devices: int,
             chunk: int | None = None, lanes: int | None = None, desc: str = "project"):
    """The project's Monte-Carlo forward pass, `sfftac_jax.montecarlo.run_rollouts` with `engine` ('queue' or
    'map'), on the first n_devices devices (one compile, then every chunk). chunk None: the whole batch in one call."""
    from sfftac_jax.montecarlo import run_rollouts

    x0s = np.asarray(x0s, dtype=np.float64)
    return run_rollouts(loop, x0s, t1, solver=solver, chunk=chunk or len(x0s), lanes=lanes, engine=engine,
                        devices=jax.devices()[:n_devices], desc=desc)


def final_q(metrics: dict, t1: float) -> np.ndarray:
    """q(t1) (B, 2) from the metrics' final tracking error z1(t1) = q(t1) - q_d(t1)."""
    q_d = np.asarray(PaperReference()(jnp.asarray(t1))[0])
    return np.asarray(metrics["final_error"]) + q_d


def float_list(text: str) -> list[float]:
    """'1e-6,1e-8' -> [1e-06, 1e-08], each > 0."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not values or not all(v > 0 and np.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: every value must be a finite number > 0")
    return values


def int_list(text: str) -> list[int]:
    """'1,64,1024' -> [1, 64, 1024], each >= 1."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: every value must be an integer >= 1")
    return values


def horizon(text: str) -> float:
    """A horizon [s] as the commands take it: > 0, a multiple of 0.01 s, at most the longest accepted."""
    t1 = positive_float(text)
    try:
        save_grid(t1, SAVE_DT)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return t1


def lanes_list(text: str) -> list[int | None]:
    """--lanes 'default' or L,L,...: rollouts vmapped together per device (None: run_rollouts' choice)."""
    parts = [v.strip() for v in text.split(",") if v.strip()]
    if not parts:
        raise argparse.ArgumentTypeError("give 'default' or comma-separated integers >= 1")
    return [None if v == "default" else positive_int(v) for v in parts]


def choice_list(choices: Sequence[str], what: str) -> Callable[[str], list[str]]:
    """An argparse type: 'a,b' -> ['a', 'b'], each one of `choices` (a `what`, e.g. "mode")."""

    def parse(text: str) -> list[str]:
        names = [m.strip() for m in text.split(",") if m.strip()]
        bad = [m for m in names if m not in choices]
        if bad or not names:
            raise argparse.ArgumentTypeError(f"unknown {what}(s) {bad}; choose from {','.join(choices)}")
        return names

    return parse


def script_parser(name: str, doc: str) -> argparse.ArgumentParser:
    """The parser of `python -m benchmarks.NAME` from its module docstring: the first paragraph is the description,
    the second the usage (argparse writes its own), the rest the epilog, with its line breaks kept."""
    parts = doc.split("\n\n", 2)
    return argparse.ArgumentParser(prog=f"python -m benchmarks.{name}", description=parts[0],
                                   formatter_class=argparse.RawDescriptionHelpFormatter,
                                   epilog=parts[2] if len(parts) > 2 else None)


def add_common_args(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument(
        "--out", type=Path, default=RESULTS_DIR / f"{name}.json", metavar="FILE.json",
        help=f"where the raw numbers go (default benchmarks/results/{name}.json)",
    )
    parser.add_argument("--seed", type=seed_int, default=0, help="seed of the initial states (default 0)")
    parser.add_argument("--repeats", type=positive_int, default=3, help="timed repeats per configuration (default 3)")


def check_out(path: Path) -> Path:
    """Check the output file's name and folder before any work is done (nothing is written on bad input; a folder
    created here is removed again if the benchmark fails)."""
    if os.fspath(path) in ("", ".") or path.name in ("", ".", ".."):
        raise OutputError(f"--out {shown(path)}: name a file, e.g. --out results/NAME.json")
    try:
        is_dir = path.is_dir()
    except OSError as e:
        raise OutputError(f"--out {shown(path)} cannot be used: {e.strerror or e}") from None
    if is_dir:
        raise OutputError(f"--out {shown(path)} is a folder; name the JSON file to write, e.g. {path / 'NAME.json'}")
    prepare_out_dir(path.parent, lock=False)  # benchmarks/results is shared by every benchmark
    return path


def script(main: Callable[[list[str] | None], int]) -> Callable[[list[str] | None], int]:
    """A benchmark's main(argv) with the project's error handling (sfftac_jax.cli.run_reporting_errors): bad input
    is one line and exit code 2, an output folder it created and left empty is removed."""

    @functools.wraps(main)
    def wrapped(argv: list[str] | None = None) -> int:
        return run_reporting_errors(main, argv)

    return wrapped


def save(path: Path, benchmark: str, config: dict, results, **extra) -> None:
    write_json(path, {"benchmark": benchmark, "machine": machine_info(), "config": config, "results": results, **extra})
    print(f"wrote {path}")


def table(rows: Sequence[dict], columns: Sequence[tuple[str, str, str]]) -> str:
    """A plain-text table; columns are (key, header, format), e.g. ("ms", "ms/rollout", ".2f")."""

    def cell(row, key, fmt):
        v = row.get(key)
        if v is None:
            return "-"
        if isinstance(v, str) or not fmt:
            return str(v)
        return format(v, fmt)

    body = [[cell(r, k, f) for k, _, f in columns] for r in rows]
    heads = [h for _, h, _ in columns]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(heads, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)
