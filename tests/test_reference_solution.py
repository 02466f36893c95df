"""The JAX rollout against an independent NumPy model integrated by SciPy, over the paper's 10 s.

The SciPy tolerances were measured against DOP853 at rtol = atol = 1e-12 (which agrees with
1e-11 and 1e-13 to 4e-10 rad), max over the saved grid of |q - q_ref|:
  SFFTAC, DOP853 1e-9: 2.4e-8 (case 1), 4.0e-9 (case 2), about 57k evaluations each;
  NSFTSMC, RK45 1e-9: 3.1e-8, 3.6e-8, about 70k evaluations each. NSFTSMC's sig^(1/3)(ed) is not
  Lipschitz at ed = 0, and there DOP853's order buys nothing: it needs 1e-10 (165k evaluations)
  for 8e-8. Either way the reference error is well below the 1e-6 rad under test.
"""

import functools

import numpy as np
import numpy_reference as ref
import pytest

from sfftac_jax import PAPER_CASES, paper_closed_loop, simulate

T1 = 10.0
Q_TOL = 1e-6
"""The accuracy the simulator promises in q [rad], over the full horizon."""

SCIPY = {"sfftac": dict(method="DOP853", rtol=1e-9, atol=1e-9), "nsftsmc": dict(method="RK45", rtol=1e-9, atol=1e-9)}

# Derived signals are compared more loosely, because they amplify the state error the solver is
# allowed. qd, eta and theta_hat are states (z2 is qd less smooth functions of q and eta): the
# solver controls them to the same relative tolerance as q, but the tracking loop turns a 1e-6
# error in q into a few 1e-6 in qd (measured 5e-6), so 1e-4 leaves a factor 20. u is a function
# of the state with a much larger modulus: SFFTAC's rho has slope ||M0|| vbar^2 / varpi2 (about
# 1e4 N m per unit z2 inside its boundary layer, 0.05 N m for dz2 = 5e-6), and NSFTSMC's
# sig^(1/3)(ed) is only 1/3-Hoelder: |M0| (1 + Gamma1 |e|) / Gamma2 * 2^(2/3) |d ed|^(1/3) is
# 0.15 N m for d ed = 1e-5. Either is 1% of u_max or less.
SIGNAL_ATOL = {"z2": 1e-4, "eta": 1e-4, "theta_hat": 1e-4, "u": {"sfftac": 0.1, "nsftsmc": 0.3}}

CASES = [(ctrl, case) for ctrl in ("sfftac", "nsftsmc") for case in (1, 2)]

# One worker runs the module, so that each (controller, case) is integrated once (`solutions` is a per-process
# cache): the SciPy reference is ~60k Python evaluations of the vector field.
pytestmark = pytest.mark.xdist_group("reference_solution")


@functools.cache
def solutions(ctrl, case):
    """(ts, SciPy states (N, 7), JAX Trajectory) for one controller and paper case."""
    x0 = np.array(PAPER_CASES[case])
    ts, xs, sol = ref.rollout(ctrl, x0, T1, **SCIPY[ctrl])
    assert sol.status == 0, sol.message
    traj = simulate(paper_closed_loop(ctrl), x0, T1)
    assert bool(traj.success)
    return ts, xs, traj


@pytest.mark.parametrize("ctrl, case", CASES)
def test_q_matches_reference_solution(ctrl, case):
    ts, xs, traj = solutions(ctrl, case)
    np.testing.assert_allclose(np.asarray(traj.t), ts, rtol=0, atol=1e-12)
    err = np.max(np.abs(np.asarray(traj.q) - xs[:, :2]), axis=1)
    worst = int(np.argmax(err))
    assert err[worst] <= Q_TOL, f"max |q - q_ref| = {err[worst]:.3g} rad at t = {ts[worst]:.2f} s"


@pytest.mark.parametrize("ctrl, case", CASES)
def test_signals_match_reference_solution(ctrl, case):
    ts, xs, traj = solutions(ctrl, case)
    expected = [ref.signals(t, x, ctrl) for t, x in zip(ts, xs, strict=True)]
    for key in ("u", "z2", "eta", "theta_hat"):
        atol = SIGNAL_ATOL[key][ctrl] if key == "u" else SIGNAL_ATOL[key]
        want = np.array([e[key] for e in expected])
        np.testing.assert_allclose(np.asarray(getattr(traj, key)), want, rtol=0, atol=atol, err_msg=key)


@pytest.mark.parametrize("ctrl, case", CASES)
def test_saved_signals_are_those_of_the_saved_state(ctrl, case):
    """The signals JAX saves equal the NumPy model's signals at JAX's own saved state: this
    isolates the derived-signal computation from integration error."""
    ts, _, traj = solutions(ctrl, case)
    states = np.concatenate(
        [np.asarray(traj.q), np.asarray(traj.qd), np.asarray(traj.theta_hat)[:, None], np.asarray(traj.eta)], axis=1
    )
    expected = [ref.signals(t, x, ctrl) for t, x in zip(ts, states, strict=True)]
    for key in ("u", "z1", "z2"):
        want = np.array([e[key] for e in expected])
        np.testing.assert_allclose(np.asarray(getattr(traj, key)), want, rtol=1e-9, atol=1e-9, err_msg=key)
