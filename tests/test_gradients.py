"""Reverse-mode gradients of the ISE through a rollout against central finite differences.

Both sides use one tight solve (Tsit5, rtol = atol = 1e-12), so that they differentiate the same
function: with the default ACCURATE solver (1e-8) the reverse pass gives the gradient of that
discretisation, measured 4e-3 away (relative) from the finite differences here, which is the
hazard docs/tuning.md describes and not an error of the adjoint. At 1e-12 the cost still jumps by
about 1e-12 where a parameter changes the adaptive step sequence, so the step is H = 1e-4: that
noise then enters as 1e-8 absolute, and the truncation error H^2 f'''/6 was measured below 3e-5
relative (H = 1e-4 against H = 1e-5 with and without a 10x tighter solve). The test tolerance,
2e-4 relative, is ten times the largest disagreement measured.
"""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfftac_jax import PAPER_CASES, PaperReference, SFFTACGains, SolverConfig, paper_closed_loop, simulate
from sfftac_jax.gains import as_arrays
from sfftac_jax.metrics import ise

T1 = 1.0
TIGHT = SolverConfig(solver=diffrax.Tsit5(), rtol=1e-12, atol=1e-12, dt=1e-5)
H = 1e-4
GAINS = ("k1", "k2", "lambda1", "lambda2", "c1", "c2", "gamma1")
RTOL = 2e-4
# Both tests call value_and_grad: in one worker it is traced once (~9 s; the XLA cache shares only the compile).
pytestmark = pytest.mark.xdist_group("gradients_reverse")


def ise_cost(gains, x0):
    """ISE of SFFTAC over [0, T1] from x0 = [q(0), qd(0)] [rad^2 s]."""
    traj = simulate(paper_closed_loop("sfftac", gains), x0, T1, solver=TIGHT)
    return ise(traj.t, traj.z1)


value_and_grad = jax.jit(jax.value_and_grad(ise_cost, argnums=(0, 1)))
forward = jax.jit(ise_cost)  # a forward pass costs a tenth of value_and_grad's


def cost(gains, x0):
    return float(forward(gains, x0))


def test_gradient_matches_central_differences():
    gains = as_arrays(SFFTACGains())
    x0 = jnp.asarray(PAPER_CASES[1])
    _, (d_gains, d_x0) = value_and_grad(gains, x0)

    for key in GAINS:

        def shifted(step, key=key):
            return eqx.tree_at(lambda g: getattr(g, key), gains, getattr(gains, key) + step)

        fd = (cost(shifted(H), x0) - cost(shifted(-H), x0)) / (2 * H)
        np.testing.assert_allclose(float(getattr(d_gains, key)), fd, rtol=RTOL, err_msg=key)

    for i in range(4):
        fd = (cost(gains, x0.at[i].add(H)) - cost(gains, x0.at[i].add(-H))) / (2 * H)
        np.testing.assert_allclose(float(d_x0[i]), fd, rtol=RTOL, err_msg=f"x0[{i}]")


def test_gradient_finite_with_initial_state_on_reference():
    """z1(0) = 0 and qd(0) = qd_d(0): sig^gamma1 at exactly 0 must not poison the reverse pass."""
    q_d, qd_d, _ = PaperReference()(jnp.asarray(0.0))
    x0 = jnp.concatenate([q_d, qd_d])
    value, (d_gains, d_x0) = value_and_grad(as_arrays(SFFTACGains()), x0)
    assert np.isfinite(float(value))
    leaves = jax.tree.leaves(d_gains) + [d_x0]
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in leaves)
    # Not trivially zero: the disturbance drives the arm off the reference at once.
    assert float(value) > 0 and np.any(np.asarray(d_x0) != 0)
