"""robots/casadi_jax.py: CasADi scalar expressions replayed in JAX equal CasADi's own evaluation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ca = pytest.importorskip("casadi")

from sfftac_jax.robots.casadi_jax import sx_function  # noqa: E402


def _expressions():
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    a = ca.sin(x[0]) * ca.cos(y[1]) - x[1] / (2.0 + x[2] ** 2)
    b = ca.sqrt(1.0 + y[0] ** 2) + ca.exp(-x[2]) * ca.log(3.0 + x[0] ** 2) + ca.atan2(y[1], 1.5 + y[0])
    c = ca.fmin(x[0], y[0]) + ca.fmax(x[1], 0.2) + ca.fabs(x[2]) + ca.tan(0.3 * y[1]) + 1.0 / (1.0 + x[1] ** 2)
    d = ca.power(2.0 + x[0] ** 2, 1.5) - 2 * y[1]
    matrix = ca.vertcat(ca.horzcat(a, b, 0.0), ca.horzcat(c, d, -a * b))  # (2, 3), with a constant entry
    return [x, y], matrix


def test_replay_equals_casadi():
    inputs, expr = _expressions()
    reference = ca.Function("f", inputs, [expr])
    fn = jax.jit(sx_function(inputs, expr))
    rng = np.random.default_rng(0)
    for _ in range(5):
        x, y = rng.normal(size=3), rng.normal(size=2)
        np.testing.assert_allclose(fn(x, y), np.asarray(reference(x, y)), rtol=1e-14, atol=1e-14)


def test_vector_output_is_1d_and_vmaps_and_differentiates():
    x = ca.SX.sym("x", 2)
    expr = ca.vertcat(x[0] * x[1], ca.sin(x[0]))
    fn = sx_function([x], expr)
    xs = jnp.array([[0.1, 2.0], [0.3, -1.0]])
    out = jax.vmap(fn)(xs)
    assert out.shape == (2, 2)
    np.testing.assert_allclose(out, np.stack([xs[:, 0] * xs[:, 1], np.sin(xs[:, 0])], axis=1))
    J = jax.jacfwd(fn)(xs[0])
    J_ref = np.asarray(ca.Function("J", [x], [ca.jacobian(expr, x)])(np.asarray(xs[0])))
    np.testing.assert_allclose(J, J_ref, rtol=1e-14)


def test_wrong_input_and_unsupported_operation_are_refused():
    x = ca.SX.sym("x", 2)
    fn = sx_function([x], x[0] + x[1])
    with pytest.raises(ValueError, match="2 entries"):
        fn(jnp.zeros(3))
    with pytest.raises(NotImplementedError, match="OP_ERF"):
        sx_function([x], ca.erf(x[0]))


def test_the_graph_is_replayed_once_per_input_shape(monkeypatch):
    """Why sx_function is jitted: a solve traces its vector field several times (and again under jvp and vmap);
    replaying the PUMA 560's graph cost ~0.1-0.35 s of Python each time."""
    import sfftac_jax.robots.casadi_jax as casadi_jax

    calls = []
    replay = casadi_jax._replay
    monkeypatch.setattr(casadi_jax, "_replay", lambda *a: calls.append(1) or replay(*a))
    x = ca.SX.sym("x", 2)
    fn = sx_function([x], ca.vertcat(x[0] * x[1], ca.sin(x[0])))
    v = jnp.array([0.1, 2.0])
    jax.make_jaxpr(lambda v: fn(v) + fn(2.0 * v))(v)
    jax.make_jaxpr(jax.vmap(lambda v: jax.jvp(fn, (v,), (v,))[1]))(jnp.stack([v, v]))
    assert len(calls) == 1
    jax.make_jaxpr(fn)(v + 1.0)  # another value of the same shape: no replay
    assert len(calls) == 1
