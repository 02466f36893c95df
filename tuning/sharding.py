"""Map a per-state function over a batch of initial states, split over every device.

Like `sfftac_jax.montecarlo.run_rollouts` with engine "map" (its `shard_over_states` over a 1-D
mesh, `lax.map` on each device, so no lockstep between rollouts on a CPU), but for any per-state
function (forward-mode gradients included, which the work queue does not serve) and with the
compiled function cached: the tuner calls the same computation every iteration with new gains, and
run_rollouts compiles afresh on every call (4-6 s each, measured).

Each state is integrated on its own (no vmap across states), so a state's result does not depend
on the other states of its batch or on the padding (a vmapped solve differs from a lone one by
round-off, 4e-4 in a gradient on a measured batch), and a resumed run repeats a fresh one exactly.
"""

import functools
import math
from collections.abc import Callable, Hashable

import equinox as eqx
import jax
import numpy as np
from jax.sharding import Mesh

from sfftac_jax.montecarlo import shard_over_states
from sfftac_jax.parameters import as_arrays

AXIS = "states"


@functools.cache
def _compiled(kind: type, fn: Callable, n_dev: int, lanes: int | None):
    # `kind` is in the key because equal NamedTuples of different classes compare equal.
    mesh = Mesh(np.array(jax.devices()[:n_dev]), (AXIS,))

    def per_device(args, rows):
        return jax.lax.map(lambda row: fn(args, row), rows, batch_size=lanes)

    return shard_over_states(per_device, mesh)


def map_states(fn: Callable[..., dict] | Hashable, args, rows, lanes: int | None = None) -> dict[str, np.ndarray]:
    """{key: (B, ...)} = fn(args, row) for every row of `rows`, as host NumPy arrays.

    rows: an array (B, d) or a pytree of arrays that share the leading axis B (e.g. (x0s, plants)).
    fn must be hashable by value (a NamedTuple with __call__), so that equal configurations share
    one compile; args is a pytree of arrays, replicated on every device. The batch is padded to
    a multiple of the device count by repeating its last row. lanes: rows vmapped together on
    a device (None: one at a time, the right choice for rollouts of very different lengths).
    """
    rows = jax.tree.map(lambda a: np.asarray(a, dtype=np.float64), rows)
    n = jax.tree.leaves(rows)[0].shape[0]
    n_dev = min(len(jax.devices()), n)
    padded = n_dev * math.ceil(n / n_dev)
    block = jax.tree.map(lambda a: np.concatenate([a, np.repeat(a[-1:], padded - n, axis=0)]), rows)
    out = _compiled(type(fn), fn, n_dev, lanes)(args, block)
    return {k: np.asarray(v)[:n] for k, v in out.items()}


def split_loop(loop) -> tuple:
    """(dynamic, static) halves of a closed loop for `map_states`: the controller's parameters (as float64
    arrays) and every other array leaf are traced (`args`); Python scalars (the closed-form arm, reference
    and disturbance) stay static, in the hashable function object, so they are compiled in as constants,
    exactly as when the loop was built inside the traced function. eqx.combine(dynamic, static) is the loop."""
    loop = eqx.tree_at(lambda lp: lp.controller.params, loop, as_arrays(loop.controller.params))
    return eqx.partition(loop, eqx.is_array)
