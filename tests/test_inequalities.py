"""The inequalities of the Lyapunov proof (docs/equations.md), on random samples, and the actuator and
adaptive-law bounds along rollouts."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import numpy_reference as ref
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sfftac_jax import paper_closed_loop, simulate
from sfftac_jax.controllers import SFFTAC
from sfftac_jax.controllers.sfftac import quadratic_fraction
from sfftac_jax.gains import SFFTACGains, as_arrays
from sfftac_jax.initial_states import sample_initial_states
from sfftac_jax.plant import paper_nominal_arm
from sfftac_jax.reference import PaperReference

N = 2
EPS = np.finfo(np.float64).eps

# Admissible gains (docs/equations.md), over ranges wide enough to leave the paper's values behind.
virtual_gains = st.fixed_dictionaries(
    dict(
        k1=st.floats(1.0, 20.0),
        k2=st.floats(0.01, 20.0),
        k3=st.floats(0.01, 20.0),
        gamma1=st.floats(0.05, 0.95),
        gamma2=st.floats(1.05, 3.0),
        varpi1=st.floats(1e-6, 1.0),
    )
)
control_gains = st.fixed_dictionaries(
    dict(
        lambda1=st.floats(1.0, 20.0),
        lambda2=st.floats(0.01, 20.0),
        lambda3=st.floats(0.01, 20.0),
        gamma1=st.floats(0.05, 0.95),
        gamma2=st.floats(1.05, 3.0),
        c1=st.floats(0.1, 5.0),
        varpi2=st.floats(1e-6, 1.0),
    )
)
# Errors from exactly 0 through the boundary layers up to large ones.
errors = st.one_of(st.just(0.0), st.floats(-1e-6, 1e-6), st.floats(-10.0, 10.0))


def gains_of(values):
    """Paper gains with `values` overridden: the NumPy dict and the package's (traced) Module."""
    full = {**ref.PAPER_GAINS, **values}
    return full, as_arrays(SFFTACGains(**full))


@jax.jit
def virtual_control(gains, z1):
    return SFFTAC(params=gains, nominal=paper_nominal_arm()).virtual_control(z1)


@jax.jit
def control(gains, t, x):
    """The package's SFFTAC at (t, x): (z2, rho) with rho recovered from v = -M0 rho (eq. 35)."""
    nominal = paper_nominal_arm()
    q, qd = x[:2], x[2:4]
    out = SFFTAC(params=gains, nominal=nominal)(t, q, qd, x[4:], PaperReference()(t), True)  # s = [theta_hat, eta]
    return out.z2, -nominal.solve_mass(nominal.mass_matrix(q), out.v)


qf = jax.jit(quadratic_fraction)


@settings(max_examples=150, deadline=None)
@given(values=virtual_gains, z_a=errors, z_b=errors)
def test_virtual_control_inequality(values, z_a, z_b):
    """z1^T alpha <= -z1^T abar + n varpi1 (Lemma 2 on eq. 22, used in eq. 30)."""
    g, gains = gains_of(values)
    z1 = np.array([z_a, z_b])
    abar = g["k1"] * z1 + g["k2"] * ref.sig(z1, g["gamma1"]) + g["k3"] * ref.sig(z1, g["gamma2"])
    alpha = np.asarray(virtual_control(gains, z1))
    assert z1 @ alpha <= -z1 @ abar + N * g["varpi1"]
    # atol: XLA on a CPU flushes subnormal results to zero.
    want = -(abar**2) * z1 / np.sqrt(z1**2 * abar**2 + g["varpi1"] ** 2)
    np.testing.assert_allclose(alpha, want, rtol=1e-12, atol=1e-300)


@settings(max_examples=150, deadline=None)
@given(
    values=control_gains,
    t=st.floats(0.0, 10.0),
    q=st.tuples(*[st.floats(-np.pi, np.pi)] * 2),
    qd=st.tuples(*[st.floats(-5.0, 5.0)] * 2),
    theta_hat=st.floats(0.0, 10.0),
    eta=st.tuples(*[st.floats(-5.0, 5.0)] * 2),
)
def test_control_inequality(values, t, q, qd, theta_hat, eta):
    """-z2^T rho <= -z2^T vbar + n varpi2 (Lemma 2 on eq. 36, used in eq. 40), with vbar from
    eq. (37) in NumPy, rho both from quadratic_fraction and from the controller's own v."""
    g, gains = gains_of(values)
    x = np.array([*q, *qd, theta_hat, *eta])
    law = ref.sfftac_law(t, x, g)
    z2, vbar = law["z2"], law["vbar"]
    bound = -z2 @ vbar + N * g["varpi2"]
    rho = np.asarray(qf(z2, vbar, g["varpi2"]))
    assert -z2 @ rho <= bound
    z2_ctrl, rho_ctrl = map(np.asarray, control(gains, t, x))
    np.testing.assert_allclose(z2_ctrl, z2, rtol=1e-12, atol=1e-12)
    # The controller's rho is recovered through a solve with M0 (relative error ~1e-15 cond(M0)), and its z2 agrees
    # with NumPy's to 1e-12: the inequality holds to that round-off, which at rho ~ 1e7 exceeds n varpi2 = 2e-6.
    assert -z2_ctrl @ rho_ctrl <= bound + 1e-12 * (np.abs(z2_ctrl) @ np.abs(rho_ctrl))
    np.testing.assert_allclose(rho_ctrl, law["rho"], rtol=1e-9, atol=1e-9 * (1 + np.abs(law["rho"]).max()))


@settings(max_examples=300, deadline=None)
@given(x=st.one_of(st.just(0.0), st.floats(-1e3, 1e3)), xbar=st.floats(-1e2, 1e2), w=st.floats(1e-8, 10.0))
def test_quadratic_fraction_is_within_varpi_of_abs(x, xbar, w):
    """Lemma 2: 0 <= |x| - x^2 / sqrt(x^2 + w^2) < w, here with x xbar in place of x."""
    for a, abar in ((x, 1.0), (x, xbar)):
        gap = abs(a * abar) - a * float(qf(a, abar, w))
        # |x| - x^2/sqrt(x^2 + w^2) ~ w^2 / (2|x|) for |x| >> w, which rounding can push a few
        # ulps of |x| below 0.
        assert -4 * EPS * abs(a * abar) <= gap < w


# A few random initial states from the Monte-Carlo distribution: large errors that saturate.
X0S = np.asarray(sample_initial_states(jax.random.key(7), 3))


@functools.cache
def rollouts(ctrl):
    return [simulate(paper_closed_loop(ctrl), x0, 1.0) for x0 in X0S]


@pytest.mark.parametrize("ctrl", ["sfftac", "nsftsmc"])
def test_input_within_saturation_along_rollouts(ctrl):
    u_max = float(SFFTACGains().u_max)
    saturated = False
    for traj in rollouts(ctrl):
        assert bool(traj.success)
        u, v = np.asarray(traj.u), np.asarray(traj.v)
        assert np.all(np.abs(u) <= u_max)
        np.testing.assert_array_equal(u, np.clip(v, -u_max, u_max))
        saturated |= bool(np.any(np.abs(v) > u_max))
    assert saturated, "no rollout reached the limit: the check above is vacuous"


def test_theta_hat_nonnegative_along_rollouts():
    for traj in rollouts("sfftac"):
        theta_hat = np.asarray(traj.theta_hat)
        assert theta_hat[0] == 0.0
        assert np.all(theta_hat >= -1e-9)
        assert theta_hat.max() > 0  # the adaptive law was exercised


qf_jacobian = jax.jit(jax.jacfwd(lambda a: quadratic_fraction(a[0], a[1], a[2])))
qf_gradient = jax.jit(jax.grad(lambda a: quadratic_fraction(a[0], a[1], a[2])))
plain_jacobian = jax.jit(jax.jacfwd(lambda a: a[1] ** 2 * a[0] / jnp.sqrt(a[0] ** 2 * a[1] ** 2 + a[2] ** 2)))


@settings(max_examples=100, deadline=None)
@given(x=st.floats(-10, 10), xbar=st.floats(-50, 50), w=st.floats(1e-3, 1.0))
@example(x=0.0, xbar=6.141277454367355e-154, w=0.125)  # a derivative of 3e-306 that one order flushes to 0
@example(x=0.0, xbar=6.464745655046175e-152, w=0.001953125)  # 2e-300: xbar^2 varpi^2 = 1.6e-308 is flushed
def test_quadratic_fraction_derivative_matches_autodiff_of_its_formula(x, xbar, w):
    """quadratic_fraction's own JVP rule (jax.custom_jvp), in x, xbar and varpi, inside and outside the layer,
    against JAX's autodiff of the plain formula xbar^2 x / sqrt(x^2 xbar^2 + varpi^2); reverse mode (the
    rule's transpose) against forward mode."""
    args = jnp.asarray([x, xbar, w])
    jac, plain = np.asarray(qf_jacobian(args)), np.asarray(plain_jacobian(args))
    # atol's floor: XLA on a CPU flushes subnormal intermediates (below 2.2e-308) to zero, so a derivative may
    # come out 0 in one order of operations and not in the other. The rule's products flush where
    # xbar^2 varpi^2 (or xbar^2 |x| varpi) < 2.2e-308, i.e. for derivatives below ~2e-299 at this test's
    # varpi >= 1e-3 and |x| <= 10 (a hypothesis draw found 2.1e-300 against 0); every larger one is held to 1e-10.
    np.testing.assert_allclose(jac, plain, rtol=1e-10, atol=1e-12 * np.abs(plain).max() + 1e-290)
    np.testing.assert_allclose(np.asarray(qf_gradient(args)), jac, rtol=1e-12, atol=1e-300)
