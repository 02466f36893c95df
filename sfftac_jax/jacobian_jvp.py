"""Forward-mode derivatives of a small map through its Jacobian.

Forward-mode gradients with respect to P parameters push P tangents through every operation of a rollout.
Where a piece of the rollout is a map of few inputs (the digital loop's plant over one tick: 3n inputs,
y and the held torque), its tangent is linear in the tangents of those inputs, so forming the Jacobian
once (one forward pass of as many directions as inputs) and applying it to the P tangents costs less
whenever P is larger than the inputs. `through_jacobian` does this without changing any value, and stays
exact when the map's parameters carry tangents too (a gradient with respect to the plant): those take a
direct JVP.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero


def through_jacobian(f, params, *xs):
    """f(params, *xs), a flat (k,) array, whose JVP in xs (each flat) is J_x dx with J formed by jacfwd.

    params: any pytree (its inexact arrays may carry tangents: they go through a direct JVP). The values
    are f's own; only the order of the derivative's arithmetic changes.
    """
    dynamic, static = eqx.partition(params, eqx.is_inexact_array)
    return _call(_Static(f, static), dynamic, *xs)


class _Static(eqx.Module):
    """f and the static half of its parameters: a hashable non-differentiable argument."""

    f: object = eqx.field(static=True)
    static: object = eqx.field(static=True)

    def __call__(self, dynamic, *xs):
        return self.f(eqx.combine(dynamic, self.static), *xs)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _call(fn, dynamic, *xs):
    return fn(dynamic, *xs)


@functools.partial(_call.defjvp, symbolic_zeros=True)
def _call_jvp(fn, primals, tangents):
    dynamic, *xs = primals
    d_dynamic, *d_xs = tangents
    argnums = tuple(range(len(xs)))

    def value(*xs):
        out = fn(dynamic, *xs)
        return out, out

    jacobians, out = jax.jacfwd(value, argnums=argnums, has_aux=True)(*xs)
    d_out = jnp.zeros_like(out)
    for jac, dx in zip(jacobians, d_xs, strict=True):
        if not isinstance(dx, SymbolicZero):
            # A broadcast and a sum rather than a dot: XLA fuses these small products into the surrounding
            # loop, where a dot would be a library call per use.
            d_out = d_out + jnp.sum(jac * dx, axis=1)
    if not all(isinstance(z, SymbolicZero) for z in jax.tree.leaves(d_dynamic, is_leaf=_is_zero)):
        d_dynamic = jax.tree.map(_instantiate, d_dynamic, is_leaf=_is_zero)
        d_out = d_out + jax.jvp(lambda dyn: fn(dyn, *xs), (dynamic,), (d_dynamic,))[1]
    return out, d_out


def _is_zero(x) -> bool:
    return isinstance(x, SymbolicZero)


def _instantiate(x):
    return jnp.zeros(x.shape, x.dtype) if isinstance(x, SymbolicZero) else x
