"""Certified tuning: every iterate keeps the fixed-time certificate T_max(gains, zeta) <= a bound.

T_max of eq. (54) is a closed form in k2, k3, lambda2, lambda3, gamma1, gamma2, c2, c3, c4 with a
`min` inside each rate (mu1 and mu2), so the feasible set {theta : T_max <= B} is not a box and no
reparametrisation maps onto it. It is kept by a projection applied to every proposed point:

- Adam: a step that would leave the set first loses its outward component along the gradient of
  log T_max (so an iterate on the boundary slides along it instead of sticking), then is shortened
  by bisection on the segment from the current iterate until T_max <= B holds.
- CMA-ES and random search: each candidate is pulled back by the same bisection towards a feasible
  anchor; CMA-ES is told the cost of the pulled-back point scaled up by the distance pulled.

The gradient of T_max is exact wherever neither min is at a tie (jnp.minimum passes the gradient
to the active branch; tests/test_certificate.py checks it against central differences). A barrier
was not used: its gradient would add a term to the tracking cost that rises without bound as the
iterate nears B and distort Adam's moments, while the projection leaves the cost as it is and
costs only evaluations of a closed form (microseconds against seconds for a batch of rollouts).
"""

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from sfftac_jax.bounds import DEFAULT_ZETA, t_max_array

from .params import Reparam

BISECTION_STEPS = 60
"""Halvings of the segment: 2^-60 of its length, far below any step of the optimisers."""


@eqx.filter_jit
def _log_t_max_and_grad(reparam: Reparam, theta, zeta: float, n: int):
    return jax.value_and_grad(lambda th: jnp.log(t_max_array(reparam.to_gains(th), zeta, n)))(theta)


class Certificate(NamedTuple):
    """The constraint T_max(gains, zeta) <= max_t_max [s] on a Reparam's theta; max_t_max = inf: none."""

    max_t_max: float
    zeta: float = DEFAULT_ZETA
    n: int = 2

    @property
    def active(self) -> bool:
        return math.isfinite(self.max_t_max)

    def t_max(self, reparam: Reparam, theta) -> float:
        """T_max [s] of the gains of theta."""
        log_t, _ = _log_t_max_and_grad(reparam, jnp.asarray(theta, jnp.float64), self.zeta, self.n)
        return math.exp(float(log_t))

    def grad_log_t_max(self, reparam: Reparam, theta) -> np.ndarray:
        """d log T_max / d theta (P,)."""
        _, g = _log_t_max_and_grad(reparam, jnp.asarray(theta, jnp.float64), self.zeta, self.n)
        return np.asarray(g)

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

    def project_step(self, reparam: Reparam, theta, theta_new) -> np.ndarray:
        """A feasible point for the step theta -> theta_new from a feasible theta: theta_new if it
        is feasible, else the step without its outward component along grad log T_max(theta),
        pulled back towards theta."""
        theta, theta_new = np.asarray(theta, np.float64), np.asarray(theta_new, np.float64)
        if self.feasible(reparam, theta_new):
            return theta_new
        step = theta_new - theta
        g = self.grad_log_t_max(reparam, theta)
        outward = float(step @ g)
        if outward > 0 and float(g @ g) > 0:
            step = step - outward / float(g @ g) * g
        return self.pull_back(reparam, theta + step, theta)

    def describe(self, reparam: Reparam, theta) -> dict:
        return {"max_t_max": self.max_t_max if self.active else None, "zeta": self.zeta,
                "t_max": self.t_max(reparam, theta)}
