"""Certified tuning: every iterate keeps the fixed-time certificate T_max(gains, zeta) <= a bound.

T_max of eq. (54) is a closed form in k2, k3, lambda2, lambda3, gamma1, gamma2, c2, c3, c4 with a
`min` inside each rate (mu1 and mu2), so the feasible set {theta : T_max <= B} is not a box and no
reparametrisation maps onto it. Since T_max falls as mu1 and mu2 grow, T_max is the max of nine smooth
functions, one per choice of the active argument of each min (`sfftac_jax.bounds.t_max_branches`),
and the set is the intersection of nine smooth constraints T_ij <= B. Every proposed point is
brought back into it:

- Adam: the step loses its outward components along the gradients of log T_ij of the constraints
  near their bound (so an iterate on the boundary slides along it, corners included), then
  `restore` corrects the point onto the set.
- CMA-ES and random search: each candidate is restored the same way; CMA-ES is told the cost of
  the restored point scaled up by the distance moved, so that its distribution learns to stay inside.

`restore` takes least-norm Gauss-Newton steps on the violated log T_ij (a few steps: the constraints
are nearly linear in the log-scale theta), and falls back to bisection on the segment to a feasible
anchor, so that the result is feasible whatever happens. A barrier was not used: its gradient would
add a term to the tracking cost that rises without bound near B and distort Adam's moments, while
the projection leaves the cost as it is and costs only evaluations of a closed form (microseconds
against seconds for a batch of rollouts). Each T_ij is smooth, so its gradient is exact; so is
that of T_max itself wherever neither min is at a tie (tests/test_certificate.py).
"""

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from sfftac_jax.bounds import DEFAULT_ZETA, t_max_branches

from .params import Reparam

BISECTION_STEPS = 60
"""Halvings of the segment: 2^-60 of its length, far below any step of the optimisers."""

NEWTON_STEPS = 20
"""Most Gauss-Newton corrections in `restore` before it falls back to bisection."""

INSIDE = 1e-9
"""`restore` aims at log T_ij <= log B - INSIDE: strictly inside, so round-off cannot leave the set."""

ACTIVE_BAND = 0.02
"""A constraint with log T_ij within this of log B counts as active for the step projection."""


@eqx.filter_jit
def _log_branches(reparam: Reparam, theta, zeta: float, n: int):
    """log T_ij (9,) and its Jacobian (9, P) with respect to theta."""

    def f(th):
        return jnp.log(t_max_branches(reparam.to_gains(th), zeta, n)).ravel()

    return f(theta), jax.jacfwd(f)(theta)


class Certificate(NamedTuple):
    """The constraint T_max(gains, zeta) <= max_t_max [s] on a Reparam's theta; max_t_max = inf: none."""

    max_t_max: float
    zeta: float = DEFAULT_ZETA
    n: int = 2

    @property
    def active(self) -> bool:
        return math.isfinite(self.max_t_max)

    def _branches(self, reparam: Reparam, theta) -> tuple[np.ndarray, np.ndarray]:
        logs, jac = _log_branches(reparam, jnp.asarray(theta, jnp.float64), self.zeta, self.n)
        return np.asarray(logs), np.asarray(jac)

    def t_max(self, reparam: Reparam, theta) -> float:
        """T_max [s] of the gains of theta (the largest T_ij)."""
        return math.exp(float(np.max(self._branches(reparam, theta)[0])))

    def grad_log_t_max(self, reparam: Reparam, theta) -> np.ndarray:
        """d log T_max / d theta (P,): the gradient of the largest branch."""
        logs, jac = self._branches(reparam, theta)
        return jac[int(np.argmax(logs))]

    def feasible(self, reparam: Reparam, theta) -> bool:
        return not self.active or self.t_max(reparam, theta) <= self.max_t_max

    def pull_back(self, reparam: Reparam, theta, anchor) -> np.ndarray:
        """The point of the segment anchor -> theta farthest from a feasible `anchor` that bisection
        finds feasible (theta itself when feasible)."""
        theta, anchor = np.asarray(theta, np.float64), np.asarray(anchor, np.float64)
        if self.feasible(reparam, theta):
            return theta
        if not self.feasible(reparam, anchor):
            raise ValueError("the anchor of a pull-back must satisfy the certificate")
        lo, hi = 0.0, 1.0
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            if self.feasible(reparam, anchor + mid * (theta - anchor)):
                lo = mid
            else:
                hi = mid
        return anchor + lo * (theta - anchor)

    def restore(self, reparam: Reparam, theta, anchor) -> np.ndarray:
        """A feasible point near theta: theta itself if feasible, else Gauss-Newton corrections of the
        violated log T_ij (least-norm steps), else the pull-back towards the feasible `anchor`."""
        x = np.asarray(theta, np.float64)
        if not self.active:
            return x
        target = math.log(self.max_t_max) - INSIDE
        for _ in range(NEWTON_STEPS):
            logs, jac = self._branches(reparam, x)
            if np.max(logs) <= math.log(self.max_t_max):
                return x
            violated = logs > target
            x = x + np.linalg.lstsq(jac[violated], target - logs[violated], rcond=None)[0]
        return self.pull_back(reparam, x, anchor)

    def project_step(self, reparam: Reparam, theta, theta_new) -> np.ndarray:
        """A feasible point for the step theta -> theta_new from a feasible theta: theta_new if it
        is feasible, else the step without its outward components along the gradients of the active
        log T_ij at theta, restored onto the set."""
        theta, theta_new = np.asarray(theta, np.float64), np.asarray(theta_new, np.float64)
        if self.feasible(reparam, theta_new):
            return theta_new
        logs, jac = self._branches(reparam, theta)
        near = logs >= math.log(self.max_t_max) - ACTIVE_BAND
        step = theta_new - theta
        held = np.zeros(len(logs), bool)
        while True:  # at most 9 rounds: each holds one more constraint
            outward = near & ~held & (jac @ step > 0)
            if not outward.any():
                break
            held |= outward
            a = jac[held]
            step = step - a.T @ np.linalg.lstsq(a @ a.T, a @ step, rcond=None)[0]
        return self.restore(reparam, theta + step, theta)


class NoCertificate(NamedTuple):
    """The certificate of a controller that has none: every point is feasible and no T_max is recorded."""

    @property
    def active(self) -> bool:
        return False

    def t_max(self, reparam: Reparam, theta) -> None:
        return None

    def feasible(self, reparam: Reparam, theta) -> bool:
        return True

    def restore(self, reparam: Reparam, theta, anchor) -> np.ndarray:
        return np.asarray(theta, np.float64)

    def project_step(self, reparam: Reparam, theta, theta_new) -> np.ndarray:
        return np.asarray(theta_new, np.float64)
