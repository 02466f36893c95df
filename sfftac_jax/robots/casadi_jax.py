"""A CasADi SX expression evaluated as a JAX function: one jnp operation per scalar instruction.

Why: adam's JAX backend runs the composite-rigid-body and Newton-Euler algorithms as some 130 tiny
batched matrix products and 500 reshapes per call, and XLA's CPU backend executes each as its own
kernel (~19 us per PUMA 560 state for the closed loop, benchmarks/RESULTS.md section 7). The same
algorithms run through adam's CasADi backend give M(q) and C qd + G as flat scalar expression graphs
(a few thousand multiply-adds, common subexpressions shared); replayed here as scalar jnp operations
they vmap to elementwise operations over the batch, which XLA fuses into a few loops (15x faster
for M, 33x for C qd + G, measured over 512 states). The result is still jit-, vmap- and jvp/grad-able, on any backend.

jaxadi (pypi) does this translation too; on the PUMA 560's M and C qd + G it compiled for 33 s and
ran at 32 us per state (it writes every level of the graph into one work array with scatters), so
this ~60-line interpreter of CasADi's public instruction API is used instead.

Two XLA pitfalls shape how the outputs are assembled (both measured on the PUMA 560, per state):
- XLA fuses the whole graph into whatever consumes its outputs. Where that consumer reads them in
  another order (jnp.stack's transposed copy, eigh's symmetrisation M + M^T), the fused loop is scalar
  and recomputes shared work per element: 25 us for C qd + G, 19 us for eigvalsh(M). A product with the
  identity ends the fusion (XLA never fuses the operands of a dot into it), so the graph is computed
  once into a buffer, whatever reads it later: 0.3 us for C qd + G, 1.7 us for M, ~3 us for eigvalsh(M).
- The scalars are gathered as a sum of one-hot vectors, not stacked: a stack is a concatenation, whose
  fused loop evaluates every entry's graph separately; the one-hot sum vectorises over the batch.
"""

import operator

import casadi as ca
import jax
import jax.numpy as jnp

from .. import trig

_BINARY = {
    ca.OP_ADD: operator.add,
    ca.OP_SUB: operator.sub,
    ca.OP_MUL: operator.mul,
    ca.OP_DIV: operator.truediv,
    ca.OP_POW: jnp.power,
    ca.OP_CONSTPOW: jnp.power,
    ca.OP_ATAN2: jnp.arctan2,
    ca.OP_FMIN: jnp.minimum,
    ca.OP_FMAX: jnp.maximum,
}
_UNARY = {
    ca.OP_ASSIGN: lambda x: x,
    ca.OP_NEG: operator.neg,
    ca.OP_SQ: lambda x: x * x,
    ca.OP_TWICE: lambda x: 2.0 * x,
    ca.OP_INV: lambda x: 1.0 / x,
    ca.OP_SIN: trig.sin,
    ca.OP_COS: trig.cos,
    ca.OP_TAN: jnp.tan,
    ca.OP_SQRT: jnp.sqrt,
    ca.OP_EXP: jnp.exp,
    ca.OP_LOG: jnp.log,
    ca.OP_FABS: jnp.abs,
}


def _program(inputs: list, output: ca.SX) -> list[tuple]:
    """CasADi's instruction list of Function(inputs -> output): (op, input slots, output slots, constant)."""
    f = ca.Function("f", inputs, [output])
    program = []
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op not in _BINARY and op not in _UNARY and op not in (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST):
            names = {getattr(ca, a): a for a in dir(ca) if a.startswith("OP_")}
            raise NotImplementedError(f"CasADi operation {names.get(op, op)} has no JAX counterpart here")
        constant = float(f.instruction_constant(k)) if op == ca.OP_CONST else None
        program.append((op, tuple(f.instruction_input(k)), tuple(f.instruction_output(k)), constant))
    return program


def _replay(program: list[tuple], inputs: list[list], n_out: int) -> list:
    """Run one instruction list on scalar JAX values; the output's nonzeros in CasADi's order."""
    work, out = {}, [None] * n_out
    for op, ins, outs, constant in program:
        if op == ca.OP_INPUT:
            work[outs[0]] = inputs[ins[0]][ins[1]]
        elif op == ca.OP_OUTPUT:
            out[outs[1]] = work[ins[0]]
        elif op == ca.OP_CONST:
            work[outs[0]] = constant
        elif op in _BINARY:
            work[outs[0]] = _BINARY[op](work[ins[0]], work[ins[1]])
        else:
            work[outs[0]] = _UNARY[op](work[ins[0]])
    return out


def sx_function(inputs: list[ca.SX], expr: ca.SX):
    """A JAX function of arrays shaped like `inputs` (column vectors: pass 1-D arrays) returning `expr`
    as a dense array of its shape (a column vector becomes 1-D)."""
    expr = ca.densify(expr)
    rows, cols = expr.shape
    program = _program(inputs, ca.vec(expr))  # column-major, as CasADi stores it
    sizes = [int(x.numel()) for x in inputs]

    def fn(*args):
        if len(args) != len(inputs):
            raise TypeError(f"expected {len(inputs)} arguments, got {len(args)}")
        scalars = []
        for a, size in zip(args, sizes, strict=True):
            a = jnp.ravel(jnp.asarray(a, jnp.float64).T)  # column-major, as CasADi reads it
            if a.shape != (size,):
                raise ValueError(f"expected an input of {size} entries, got {a.shape[0]}")
            scalars.append([a[i] for i in range(size)])
        values = _replay(program, scalars, rows * cols)
        # A sum of one-hot vectors, then a product with the identity (see the module docstring).
        basis = jnp.eye(rows * cols, dtype=jnp.float64)
        flat = sum(jnp.asarray(v, jnp.float64) * basis[k] for k, v in enumerate(values)) @ basis
        return jnp.reshape(flat, (cols, rows)).T[:, 0] if cols == 1 else jnp.reshape(flat, (cols, rows)).T

    # Jitted, so that the graph is replayed once per input shape and transformation: a solve traces its vector
    # field several times (diffrax: 7 for one simulate), and the tuner's gradient again under jvp and vmap; each
    # replay of the PUMA 560's ~2000-instruction M cost 0.1-0.35 s of Python. XLA inlines the call (M vmapped
    # alone moved in its last bits, fusion; the PUMA tuning run's report did not). Measured (benchmarks/RESULTS.md,
    # section 7): a PUMA simulate's tracing 8.9 -> 2.5 s, the digital tuner step's compile 21.3 -> 13.8 s
    # (forward) and 141.7 -> 117.1 s (gradient), the PUMA tuning command 9 min 29 s -> 7 min 44 s.
    return jax.jit(fn)
