"""Monte-Carlo over initial states: every rollout through one compiled function, sharded over every device.

The batch axis is split over a 1-D mesh of all devices (`jax.devices()`: every CPU core once
`use_all_cpu_cores` has run, every GPU, and every process's devices under `jax.distributed`).
Large batches run in chunks of a fixed size (one compile serves every chunk; the last chunk is
padded with a copy of a real state), which bounds device memory and paces the progress bar.

A vmapped adaptive solve runs in lockstep, every lane iterating until the slowest lane is done, and
one SFFTAC rollout takes 4.5k..140k Tsit5 steps depending on its initial state. Two engines avoid
that waste on each device:

- "queue" (default): `queue.queue_metrics`, `lanes` rollouts in flight, each lane refilled with the
  next state as soon as its rollout ends. The states are sorted by decreasing ||z1(0)|| (a proxy
  for the step count) and dealt round-robin to the devices, so every device gets the same mix and
  the long rollouts start first. 2x the throughput of "map" on 2 CPU cores (benchmarks/RESULTS.md).
- "map": `jax.lax.map` of `batch.rollout_metrics` (diffrax's own loop), `lanes` states vmapped
  at a time; on a CPU one at a time. The reference the queue is tested against.

See docs/montecarlo.md for the measurements.

`map_states` is the same engine for any hashable per-row function (the tuner's costs, gradients and held-out
metrics): the rows sharded over every device by `shard_over_states`, `lax.map` on each, the compiled program
cached across calls; `split_loop` splits a closed loop into the traced and static halves it takes.
"""

import functools
import math
import os
import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float
from tqdm import tqdm

from .batch import rollout_metrics
from .closed_loop import ClosedLoop
from .digital import DigitalLoop, digital_rollout_metrics, row_key
from .metrics import TOL
from .parameters import as_arrays
from .plant import AbstractManipulator
from .queue import queue_metrics
from .simulate import ACCURATE, SAVE_DT, SolverConfig, as_traced, save_grid
from .uncertainty import batch_of

AXIS = "rollouts"
"""The mesh axis the batch is split over."""

DEFAULT_CHUNK = 512
"""Rollouts per compiled call: bounds memory and sets the progress bar's step (on 2 CPU cores about
40 s). Each chunk ends with a tail in which the queue's lanes fall idle, so larger is faster."""

ENGINES = ("queue", "map")

QUEUE_LANES_CPU = 64
"""Most rollouts in flight per CPU device for the queue. 512 states on 2 cores, paper gains, quiet machine
(2026-12-15): STIFF 43.7 rollouts/s with 64 lanes against 40.3 with 32, 41.1 with 128 and 33.5 with 16;
ACCURATE 10.0 against 9.7 with 32; compile 3.0 s (ACCURATE) and 8.1 s (STIFF). An earlier measurement with
ACCURATE: 128 lanes took 77 s instead of 3 s to compile (benchmarks/RESULTS.md)."""

DIGITAL_LANES = 16
"""Digital rollouts vmapped together per device (`sfftac_jax.digital`): a fixed grid, so no lane waits for
another; measured in docs/digital.md."""


CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA options for run_rollouts' programs (the Monte-Carlo, continuous and digital) on CPUs. XLA's older
(non-fusion) emitters compile STIFF's program in 6-7.6 s instead of 9 s and run it 1.05x faster, ACCURATE's
1.2x, the digital loop's 1.3-1.6x (interleaved A/B runs, benchmarks/RESULTS.md section 0). The arithmetic is
reordered, so a continuous rollout's last bits move and the step control amplifies them (ISE ~1e-5
relative): STIFF was validated against ACCURATE again with them (docs/montecarlo.md). The tuner's gradients
(map_states) take them only on the digital loop of an arm without closed-form dynamics, where they are 7-9x
faster (`tuning.objective.gradient_compiler_options`); on the two-link arm they made the forward-mode
gradient 1.38x slower. A jaxlib without the option compiles without it (`_compile_with`); set this to {}
for XLA's defaults."""


def digital_lanes(per_device: int) -> int:
    """Lanes for a device's share of digital rollouts: all of them in one vmap, at most DIGITAL_LANES."""
    return min(DIGITAL_LANES, per_device)


ROLLOUTS_PER_LANE = 4
"""On a CPU the queue gives each lane at least this many rollouts of its block: with fewer, the
lanes run in near lockstep. Measured on 2 devices: 64 states ran at 9.3 rollouts/s with 8 lanes
(4 per lane) against 4.1 with 32; 256 states at 13.5 with 32 lanes against 9.4 with 8."""

ENVELOPE_PERCENTILES = (5.0, 50.0, 95.0, 100.0)
"""Percentiles of err(t) over the batch stored as the error envelope."""


def rollout_mesh(devices=None) -> Mesh:
    """A 1-D mesh named `AXIS` over `devices` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (AXIS,))


def _all_cpu(mesh: Mesh) -> bool:
    return all(d.platform == "cpu" for d in mesh.devices.flat)


def default_lanes(mesh: Mesh, per_device: int, engine: str = "queue") -> int:
    """Rollouts vmapped together on one device. On CPUs: for the queue, per_device / ROLLOUTS_PER_LANE
    up to QUEUE_LANES_CPU (at least 1); for "map", 1 (no lockstep). Elsewhere (GPUs, unmeasured): the
    whole block, which on a GPU runs in parallel."""
    if _all_cpu(mesh):
        return min(QUEUE_LANES_CPU, max(1, per_device // ROLLOUTS_PER_LANE)) if engine == "queue" else 1
    return per_device


BYTES_PER_POINT_HOST = 3 * 8
"""Host bytes per (rollout, saved time) of a batch: err (float64) is gathered per chunk, concatenated and put
back in row order by `run_rollouts`, three copies at the peak."""
BYTES_PER_POINT_CHUNK = 32 * 8 + 1 + 8 + 8 + 1
"""Device bytes per (rollout in a chunk, saved time): the queue's saved states (float64; up to 32 of them, a
6-joint SFFTAC loop has 19) and their flags, then err and sq (float64) and finite (bool)."""


def available_memory() -> int | None:
    """Bytes of memory this machine can still hand out (Linux MemAvailable, else free pages); None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def batch_memory(n: int, t1: float, chunk: int = DEFAULT_CHUNK) -> int:
    """Estimated peak bytes of `run_rollouts` over n states to t1: the per-rollout error curves on the SAVE_DT
    grid dominate (the rest is O(n) or O(chunk) without the grid's factor)."""
    points = len(save_grid(t1, SAVE_DT))
    return n * points * BYTES_PER_POINT_HOST + min(chunk, n) * points * BYTES_PER_POINT_CHUNK


def check_batch_fits(n: int, t1: float, chunk: int = DEFAULT_CHUNK, available: int | None = None) -> None:
    """ValueError, before anything is allocated, if n rollouts to t1 need more memory than is available
    (`available_memory` unless given), naming the largest batch that fits. A batch of 10^12 states otherwise
    ends in an XLA abort (exit 134) while the states are drawn."""
    available = available_memory() if available is None else available
    need = batch_memory(n, t1, chunk)
    if available is None or need <= available:
        return
    points = len(save_grid(t1, SAVE_DT))
    fits = available // (points * (BYTES_PER_POINT_HOST + BYTES_PER_POINT_CHUNK))
    raise ValueError(
        f"{n} rollouts to t1 = {t1:g} s need about {need / 2**30:.3g} GiB ({points} saved times each), more than "
        f"the {available / 2**30:.3g} GiB of memory available: at most about {fits} rollouts fit at this horizon"
    )


@dataclass
class MonteCarloRun:
    """The metrics of every rollout (host NumPy arrays, leading axis N, see `rollout_metrics`) and
    how they were computed: compile and run wall seconds, the devices, chunk and lanes used, and
    how many padding rollouts the last chunk carried."""

    metrics: dict[str, np.ndarray]
    compile_s: float
    run_s: float
    devices: list[str]
    engine: str
    chunk: int
    lanes: int
    n_padded: int

    @property
    def rollouts_per_s(self) -> float:
        n = len(self.metrics["settle_time"])
        return n / self.run_s if self.run_s > 0 else math.inf


def _replicated(tree, mesh: Mesh):
    """Every array leaf of `tree` as a global array replicated on `mesh` (works across processes:
    each process supplies its own copy, which must be the same everywhere)."""
    sharding = NamedSharding(mesh, PartitionSpec())

    def put(a):
        a = np.asarray(a)
        return jax.make_array_from_callback(a.shape, sharding, lambda idx: a[idx])

    return jax.tree.map(put, tree)


def shard_over_states(per_device, mesh: Mesh, compiler_options: dict | None = None):
    """jit(shard_map) of per_device(args, block): args replicated, the leading axis of the block and of
    every output split over the mesh's single axis (the engine of both run_rollouts and map_states), compiled
    with XLA `compiler_options` if given."""
    (axis,) = mesh.axis_names
    return jax.jit(
        jax.shard_map(
            per_device,
            mesh=mesh,
            in_specs=(PartitionSpec(), PartitionSpec(axis)),
            out_specs=PartitionSpec(axis),
            # diffrax's while loops start from replicated constants and carry per-device values, which
            # the varying-axis check rejects; the blocks never communicate, so the check has nothing to guard.
            check_vma=False,
        ),
        compiler_options=compiler_options or None,
    )


def _compile(loop: ClosedLoop, mesh: Mesh, chunk: int, rows, t1: float, solver, tol, lanes: int, engine,
             digital: DigitalLoop | None = None, noise_seed: int = 0):
    """Lower and compile the sharded rollout function for a block of `chunk` rows like `rows` = (x0s, plants),
    or (x0s, plants, row numbers) for the digital loop (each row's noise key is folded from its number)."""

    def per_device(loop, rows):
        if digital is not None:  # a fixed grid: every rollout costs the same, so vmapped lanes waste nothing

            def one_digital(row):
                x0, plant, idx = row
                key = row_key(noise_seed, idx)
                return digital_rollout_metrics(loop.with_plant(plant), x0, t1, digital, key, tol)

            return jax.lax.map(one_digital, rows, batch_size=lanes if lanes > 1 else None)
        if engine == "queue":
            return queue_metrics(loop, rows, jnp.asarray(save_grid(t1, SAVE_DT)), solver, lanes, tol)

        def one(row):
            x0, plant = row
            return rollout_metrics(loop.with_plant(plant), x0, t1, solver=solver, tol=tol)

        return jax.lax.map(one, rows, batch_size=lanes if lanes > 1 else None)

    fn = shard_over_states(per_device, mesh)
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    spec = jax.tree.map(lambda a: jax.ShapeDtypeStruct((chunk, *a.shape[1:]), jnp.float64, sharding=sharding), rows)
    options = CPU_COMPILER_OPTIONS if _all_cpu(mesh) else None
    return _compile_with(fn.lower(loop, spec), options)


def with_known_options(run: Callable[[tuple], object], options: dict | None):
    """run(the XLA `options` as a sorted tuple of (name, value)), or run(()) (XLA's defaults) where this jaxlib
    does not know one of them; any other error raises. The one fallback of every program compiled with options
    (run_rollouts', map_states', the tuner's worst-plant search)."""
    key = tuple(sorted((options or {}).items()))
    if key:
        try:
            return run(key)
        except Exception as e:  # jax.errors.JaxRuntimeError, XlaRuntimeError in older jaxlibs
            if "No such compile option" not in str(e):
                raise
    return run(())


def _compile_with(lowered, options: dict | None):
    """lowered.compile() with XLA `options`, or without them where this jaxlib does not know one of them."""
    return with_known_options(lambda key: lowered.compile(compiler_options=dict(key) or None), options)


_COMPILED: dict = {}
"""run_rollouts' compiled programs by everything that shapes them (a few MB each; a process compiles a few)."""


def _signature(tree) -> tuple:
    """What a compiled program depends on in a pytree: its structure (static fields included) and leaf shapes."""
    leaves = jax.tree.leaves(tree)
    return jax.tree.structure(tree), tuple((np.shape(a), str(getattr(a, "dtype", type(a)))) for a in leaves)


def _deal(rows: np.ndarray, n_dev: int) -> np.ndarray:
    """Rows 0, 1, 2, ... dealt like cards: device d's block holds rows d, d + n_dev, d + 2 n_dev, ..."""
    return rows.reshape(-1, n_dev, *rows.shape[1:]).swapaxes(0, 1).reshape(rows.shape)


def _undeal(values: np.ndarray, n_dev: int) -> np.ndarray:
    """The inverse of `_deal` on the leading axis."""
    return values.reshape(n_dev, -1, *values.shape[1:]).swapaxes(0, 1).reshape(values.shape)


def _to_host(tree) -> dict[str, np.ndarray]:
    """Global arrays -> NumPy on every process (a gather across processes under jax.distributed)."""
    if jax.process_count() > 1:
        return {k: np.asarray(v) for k, v in multihost_utils.process_allgather(tree, tiled=True).items()}
    return {k: np.asarray(v) for k, v in jax.device_get(tree).items()}


def run_rollouts(
    loop: ClosedLoop,
    x0s: Float[Array, "N 2n"],
    t1: float = 10.0,
    *,
    plants: AbstractManipulator | None = None,
    solver: SolverConfig = ACCURATE,
    tol: float = TOL,
    chunk: int = DEFAULT_CHUNK,
    lanes: int | None = None,
    engine: str = "queue",
    devices=None,
    progress: bool = True,
    desc: str = "rollouts",
    digital: DigitalLoop | None = None,
    noise_seed: int = 0,
) -> MonteCarloRun:
    """`rollout_metrics` for every row of x0s (N, 2n), sharded over `devices` in chunks, in row order.

    plants: the true plant of each rollout, a batch with leading axis N (`sfftac_jax.uncertainty`);
    default: the loop's own plant for every row. chunk is rounded up to a multiple of the device
    count (and down to what N needs); lanes defaults to `default_lanes`; engine is "queue" or "map"
    (see the module docstring). digital: the sampled controller of `sfftac_jax.digital` instead of the
    continuous loop (engine and solver are then unused), row i's sensor noise keyed by
    fold_in(PRNGKey(noise_seed), i), so a row's noise does not depend on the chunking. Every process of a
    jax.distributed run must call this with the same arguments; each gets the full result.
    """
    x0s = np.asarray(x0s, dtype=np.float64)
    if x0s.ndim != 2 or x0s.shape[0] < 1:
        raise ValueError(f"initial states must be an (N, 2n) array with N >= 1, got shape {x0s.shape}")
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    save_grid(t1, SAVE_DT)
    mesh = rollout_mesh(devices)
    n_dev = mesh.size
    n = x0s.shape[0]
    plants = batch_of(loop.plant, n) if plants is None else plants
    rows = jax.tree.map(lambda a: np.asarray(a, np.float64), (x0s, plants))
    if digital is not None:
        rows = (*rows, np.arange(n, dtype=np.float64))
        engine = "digital"
    if any(a.shape[:1] != (n,) for a in jax.tree.leaves(rows)):
        raise ValueError(f"every leaf of plants needs a leading axis of {n} (one plant per initial state)")
    chunk = n_dev * math.ceil(min(chunk, n) / n_dev)
    per_device = chunk // n_dev
    if lanes is None:
        lanes = digital_lanes(per_device) if digital is not None else default_lanes(mesh, per_device, engine)
    else:
        lanes = min(lanes, per_device)

    # Longest rollouts first (the queue's tail is then short ones), and each chunk dealt round-robin
    # to the devices, so that every device gets an equal share of long and short rollouts.
    q_d0 = np.asarray(loop.reference(jnp.asarray(0.0))[0])
    order = np.argsort(-initial_error_norm(x0s, q_d0), kind="stable")

    loop = _replicated(as_traced(loop), mesh)  # its plant is replaced by each row's inside the compiled function
    row_sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    t_start = time.perf_counter()
    # One compile serves every call with the same program: other gains, plants or states are arguments.
    key = (_signature(loop), _signature(rows), tuple(mesh.devices.flat), chunk, t1, solver, tol, lanes, engine, digital,
           noise_seed, tuple(sorted(CPU_COMPILER_OPTIONS.items())))
    compiled = _COMPILED.get(key)
    if compiled is None:
        compiled = _COMPILED[key] = _compile(loop, mesh, chunk, rows, t1, solver, tol, lanes, engine, digital,
                                             noise_seed)
    compile_s = time.perf_counter() - t_start

    parts = []
    n_chunks = math.ceil(n / chunk)
    t_start = time.perf_counter()
    with tqdm(total=n, desc=desc, unit="rollout", disable=not progress or jax.process_index() != 0) as bar:
        for i in range(n_chunks):
            idx = order[i * chunk : (i + 1) * chunk]
            # Padding repeats the last (shortest) row: a real rollout, so it cannot fail where the batch does not.
            idx_padded = np.concatenate([idx, np.repeat(idx[-1:], chunk - len(idx))])
            block = jax.tree.map(lambda a, idx_padded=idx_padded: _deal(a[idx_padded], n_dev), rows)
            block_global = jax.tree.map(
                lambda b: jax.make_array_from_callback(b.shape, row_sharding, lambda ix, b=b: b[ix]), block
            )
            out = _to_host(compiled(loop, block_global))
            parts.append({k: _undeal(v, n_dev)[: len(idx)] for k, v in out.items()})
            bar.update(len(idx))
    run_s = time.perf_counter() - t_start

    metrics = {}
    for k in parts[0]:
        sorted_values = np.concatenate([p[k] for p in parts])
        metrics[k] = np.empty_like(sorted_values)
        metrics[k][order] = sorted_values
    return MonteCarloRun(
        metrics=metrics,
        compile_s=compile_s,
        run_s=run_s,
        devices=[f"{d.platform}:{d.id}" for d in mesh.devices.flat],  # str(d) differs between jax versions
        engine=engine,
        chunk=chunk,
        lanes=lanes,
        n_padded=n_chunks * chunk - n,
    )


# ---- any per-row function over rows sharded over every device (the tuner's engine) -----------------
#
# Like run_rollouts with engine "map" (shard_over_states over a 1-D mesh, `lax.map` on each device, so no
# lockstep between rollouts on a CPU), but for any per-row function (forward-mode gradients included, which
# the work queue does not serve) and with the compiled function cached: the tuner calls the same computation
# every iteration with new gains, and run_rollouts compiles afresh on every call (4-6 s each, measured).
#
# Each row is integrated on its own (no vmap across rows unless `lanes` asks for it), so a row's result does
# not depend on the other rows of its batch or on the padding (a vmapped solve differs from a lone one by
# round-off, 4e-4 in a gradient on a measured batch), and a resumed tuner run repeats a fresh one exactly.


@functools.cache
def _compiled_map(kind: type, fn: Callable, n_dev: int, lanes: int | None, options: tuple = ()):
    """map_states' program for `fn` on the first n_dev devices (one per distinct fn, device count, lanes and
    XLA options, a sorted tuple of (name, value), applied on CPUs only). `kind` is in the key because equal
    NamedTuples of different classes compare equal."""
    mesh = rollout_mesh(jax.devices()[:n_dev])

    def per_device(args, rows):
        return jax.lax.map(lambda row: fn(args, row), rows, batch_size=lanes)

    return shard_over_states(per_device, mesh, dict(options) if options and _all_cpu(mesh) else None)


def map_states(fn: Callable[..., dict] | Hashable, args, rows, lanes: int | None = None,
               compiler_options: dict | None = None, pad_to: int | None = None) -> dict[str, np.ndarray]:
    """{key: (B, ...)} = fn(args, row) for every row of `rows`, sharded over every device, as host NumPy arrays.

    rows: an array (B, d) or a pytree of arrays that share the leading axis B (e.g. (x0s, plants)).
    fn must be hashable by value (a NamedTuple with __call__), so that equal configurations share
    one compile; args is a pytree of arrays, replicated on every device. The batch is padded to
    a multiple of the device count by repeating its last row, and to at least `pad_to` rows if given (so that
    batches of other sizes run one compiled program, `tuning.heldout.lane_groups`). lanes: rows vmapped together on
    a device (None: one at a time, the right choice for rollouts of very different lengths).
    compiler_options: XLA options on CPUs (e.g. CPU_COMPILER_OPTIONS; a jaxlib that does not know one
    compiles without them, as run_rollouts).
    """
    rows = jax.tree.map(lambda a: np.asarray(a, dtype=np.float64), rows)
    n = jax.tree.leaves(rows)[0].shape[0]
    n_dev = min(len(jax.devices()), n)
    padded = n_dev * math.ceil(max(n, pad_to or n) / n_dev)
    block = jax.tree.map(lambda a: np.concatenate([a, np.repeat(a[-1:], padded - n, axis=0)]), rows)
    out = with_known_options(lambda key: _compiled_map(type(fn), fn, n_dev, lanes, key)(args, block), compiler_options)
    return {k: np.asarray(v)[:n] for k, v in out.items()}


def split_loop(loop: ClosedLoop) -> tuple:
    """(dynamic, static) halves of a closed loop for `map_states`: the controller's parameters (as float64
    arrays) and every other array leaf are traced (`args`); Python scalars (the closed-form arm, reference
    and disturbance) stay static, in the hashable function object, so they are compiled in as constants,
    exactly as when the loop was built inside the traced function. eqx.combine(dynamic, static) is the loop."""
    loop = eqx.tree_at(lambda lp: lp.controller.params, loop, as_arrays(loop.controller.params))
    return eqx.partition(loop, eqx.is_array)


# ---- statistics over a batch (NumPy, on the host) -------------------------------------------------


def initial_error_norm(x0s: np.ndarray, q_d0: np.ndarray) -> np.ndarray:
    """||z1(0)|| = ||q(0) - q_d(0)|| for each row [q, qd] of x0s (N, 2n); q_d0 (n,)."""
    n = x0s.shape[1] // 2
    return np.linalg.norm(x0s[:, :n] - np.asarray(q_d0)[None, :], axis=1)


def error_envelope(err: np.ndarray, percentiles=ENVELOPE_PERCENTILES) -> np.ndarray:
    """Percentiles over the batch of err(t) (N, T) at every grid time: (len(percentiles), T).

    Rows with any non-finite value (failed rollouts, listed separately) are left out; all-NaN if
    no row is finite.
    """
    finite = np.all(np.isfinite(err), axis=1)
    if not finite.any():
        return np.full((len(percentiles), err.shape[1]), np.nan)
    return np.percentile(err[finite], percentiles, axis=0)


def percentile_inf(x: np.ndarray, q: float) -> float:
    """np.percentile's linear interpolation for data that may hold +inf (never-settled rollouts):
    +inf as soon as the upper of the two interpolated order statistics is +inf. NaN is an error."""
    x = np.sort(np.asarray(x, dtype=np.float64).ravel())
    if x.size == 0 or np.isnan(x).any():
        raise ValueError("percentile_inf needs a non-empty array without NaN")
    h = (x.size - 1) * q / 100.0
    lo, hi = math.floor(h), math.ceil(h)
    if np.isinf(x[hi]):
        return math.inf
    return float(x[lo] + (h - lo) * (x[hi] - x[lo]))


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson's correlation coefficient; NaN for fewer than 2 points or a constant input."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2:
        return math.nan
    dx, dy = x - x.mean(), y - y.mean()
    denom = math.sqrt(float(dx @ dx) * float(dy @ dy))
    return float(dx @ dy) / denom if denom > 0 else math.nan


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..N with ties given their mean rank (settling times on a 0.01 s grid tie often)."""
    x = np.asarray(x, float)
    order = np.argsort(x, kind="stable")
    sorted_x = x[order]
    # Each run of equal values shares the mean of the ranks it spans.
    starts = np.flatnonzero(np.r_[True, sorted_x[1:] != sorted_x[:-1]])
    ends = np.r_[starts[1:], x.size]
    mean_rank = (starts + ends + 1) / 2.0
    ranks = np.empty(x.size)
    ranks[order] = np.repeat(mean_rank, ends - starts)
    return ranks


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation: Pearson's of the average ranks."""
    return pearson(average_ranks(x), average_ranks(y))


def log_slope(norm: np.ndarray, settle: np.ndarray) -> float:
    """Least-squares slope d(settle time) / d(log ||z1(0)||) [s per e-fold]; NaN if undetermined."""
    x = np.log(np.asarray(norm, float))
    y = np.asarray(settle, float)
    if x.size < 2 or np.ptp(x) == 0:
        return math.nan
    dx = x - x.mean()
    return float(dx @ (y - y.mean()) / (dx @ dx))


def median_by_bins(norm: np.ndarray, settle: np.ndarray, n_bins: int = 5) -> list[dict]:
    """Median settling time in n_bins equal-count bins of ||z1(0)||, from the smallest norms up.

    Never-settled rollouts count as +inf, so a bin's median is inf (null in JSON) only if at
    least half of its rollouts never settled.
    """
    order = np.argsort(norm, kind="stable")
    out = []
    for idx in np.array_split(order, n_bins):
        if idx.size == 0:
            continue
        out.append(
            {
                "z1_0_norm_min": float(norm[idx].min()),
                "z1_0_norm_max": float(norm[idx].max()),
                "n": int(idx.size),
                "settle_time_p50": percentile_inf(settle[idx], 50.0),
            }
        )
    return out


def batch_statistics(metrics: dict[str, np.ndarray], x0s: np.ndarray, norm: np.ndarray, u_max: float) -> dict:
    """The per-controller statistics of summary.json (see docs/montecarlo.md for every field).

    Settling-time percentiles are over all N rollouts (never settled = +inf, null in JSON);
    correlations and the slope are over the settled rollouts; failed rollouts are listed with
    their initial states and the last time with finite values.
    """
    settle = metrics["settle_time"]
    settled = np.isfinite(settle)
    failed = np.flatnonzero(~metrics["success"])
    max_u = metrics["max_abs_u"]
    return {
        "settle_time_p50": percentile_inf(settle, 50.0),
        "settle_time_p95": percentile_inf(settle, 95.0),
        "settle_time_max": float(np.max(settle)),
        "settle_time_max_settled": float(np.max(settle[settled])) if settled.any() else math.nan,
        "fraction_settled": float(np.mean(settled)),
        "n_settled": int(settled.sum()),
        "pearson_settle_vs_z1_0_norm": pearson(norm[settled], settle[settled]),
        "spearman_settle_vs_z1_0_norm": spearman(norm[settled], settle[settled]),
        "slope_settle_vs_log_z1_0_norm": log_slope(norm[settled], settle[settled]),
        "settle_time_p50_by_z1_0_norm": median_by_bins(norm, settle),
        "ise_p50": float(np.median(metrics["ise"])),
        "ise_p95": float(np.percentile(metrics["ise"], 95.0)),
        "ise_max": float(np.max(metrics["ise"])),
        "final_error_max": float(np.max(np.abs(metrics["final_error"]))),
        "max_abs_u_max": [float(x) for x in np.max(max_u, axis=0)],
        "fraction_saturated": float(np.mean(np.any(max_u >= u_max * (1.0 - 1e-9), axis=1))),
        "failed": {
            "count": int(failed.size),
            "rollouts": [
                {"index": int(i), "x0": [float(v) for v in x0s[i]], "t_reached": float(metrics["t_reached"][i])}
                for i in failed
            ],
        },
    }
