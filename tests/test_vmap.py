"""A vmapped batch of rollouts equals a Python loop of single rollouts, over initial states and
over a gain at once (the Monte-Carlo batches the first way, a population-based tuner the second).

Rows are not bit-identical: XLA's batched kernels round differently from the unbatched ones in
the last ulp, and where that flips one accept/reject decision of the adaptive step the two
solutions differ by the solver's own error (measured: one step of 430 more, 1.3e-8 rad in q,
1.5e-7 in qd, 6.8e-7 in z2, 6e-6 N m in u). The tolerances below sit at the simulator's
accuracy, 1e-6 rad in q and 1e-5 in the rates, and u's at z2's times the slope of rho inside its
boundary layer, ||M0|| vbar^2 / varpi2 ~ 1e4 N m per unit z2. Mixing up rows, or a gain that
does not reach its row, is off by far more.
"""

import jax
import jax.numpy as jnp
import numpy as np

from sfftac_jax import PAPER_CASES, SFFTACGains, paper_closed_loop, simulate

T1 = 1.0
X0S = np.array([PAPER_CASES[1], PAPER_CASES[2], (-0.4, 2.1, 0.8, -0.5)])
K1S = np.array([1.0, 3.0, 1.7])
ATOL = {"q": 1e-6, "qd": 1e-5, "z1": 1e-6, "z2": 1e-5, "eta": 1e-5, "theta_hat": 1e-5, "u": 0.1, "v": 0.1}


def rollout(x0, k1):
    return simulate(paper_closed_loop("sfftac", SFFTACGains(k1=k1)), x0, T1)


def test_vmap_over_initial_states_and_gain_equals_loop():
    batched = jax.vmap(rollout)(jnp.asarray(X0S), jnp.asarray(K1S))
    singles = [rollout(x0, float(k1)) for x0, k1 in zip(X0S, K1S, strict=True)]
    for b, single in enumerate(singles):
        assert bool(batched.success[b]) and bool(single.success)
        np.testing.assert_array_equal(np.asarray(batched.t[b]), np.asarray(single.t))
        np.testing.assert_array_equal(np.asarray(batched.q_ref[b]), np.asarray(single.q_ref))
        for name, atol in ATOL.items():
            got, want = np.asarray(getattr(batched, name)[b]), np.asarray(getattr(single, name))
            np.testing.assert_allclose(got, want, rtol=0, atol=atol, err_msg=f"{name}, row {b}")
        assert abs(int(batched.num_steps[b]) - int(single.num_steps)) <= 0.02 * int(single.num_steps)
    # Each row saw its own x0 and k1: same x0 with another k1, or another x0, gives another rollout.
    other = rollout(X0S[1], float(K1S[0]))
    assert np.max(np.abs(np.asarray(batched.q[1]) - np.asarray(other.q))) > 1e-4
    assert np.max(np.abs(np.asarray(batched.q[0]) - np.asarray(batched.q[1]))) > 1e-2
