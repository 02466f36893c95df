"""The closed loop: true plant + disturbance + saturation + a controller that knows the nominal plant.

State layout (docs/equations.md): x = [q (n), qd (n), s (m)], s the controller's own state (m =
controller.state_size(n): SFFTAC's [theta_hat, eta], m = n + 1; a PID's integral, m = n; none for NSFTSMC
and the PDs), zero at t = 0.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .controllers import AbstractController
from .plant import AbstractManipulator


class ClosedLoop(eqx.Module):
    """M(q) qdd + C qd + G = sat(v) + d(t), v from `controller` (which sees only nominal M0, C0, G0)."""

    plant: AbstractManipulator
    controller: AbstractController
    reference: eqx.Module  # t -> (q_d, qd_d, qdd_d): PaperReference or reference.ExponentialReference
    disturbance: eqx.Module  # t -> d(t), with a `scale`: PaperDisturbance or disturbance.JointDisturbance
    saturation: bool = eqx.field(static=True, default=True)
    n: int = eqx.field(static=True, default=2)

    @property
    def state_size(self) -> int:
        """Size of the closed-loop state, 2n + the controller's own."""
        return 2 * self.n + self.controller.state_size(self.n)

    def initial_state(self, x0: Float[Array, " 2n"]) -> Float[Array, " m"]:
        """[q(0), qd(0)] extended with the controller's own state, zero."""
        return jnp.concatenate([x0, jnp.zeros(self.controller.state_size(self.n), dtype=x0.dtype)])

    def with_plant(self, plant: AbstractManipulator) -> "ClosedLoop":
        """The same loop around another true plant (the controller's nominal model is unchanged)."""
        return eqx.tree_at(lambda loop: loop.plant, self, plant)

    def actuator(self, v):
        """u = sat(v) = clip(v, -u_max, u_max) (eq. 2), or v when saturation is off."""
        if not self.saturation:
            return v
        u_max = self.controller.u_max
        return jnp.clip(v, -u_max, u_max)

    def evaluate(self, t, x):
        """Everything at (t, x): the state derivative and the derived signals."""
        # For an arm with closed-form dynamics (the two-link arm) jitted, so that a program traces the loop once
        # per input shape: diffrax calls the vector field at 7 sites of a solve and the saved signals at 4, and
        # each call replayed the controller and the plant in Python (~0.25 s). XLA inlines the nested program: the
        # same values bit for bit (benchmarks/RESULTS.md, section 6). An arm whose dynamics are a CasADi graph has
        # the graph jitted already (robots/casadi_jax.py), which takes most of its tracing; on the PUMA 560 the jit
        # here showed no gain beyond this machine's noise (its Monte-Carlo's rollouts 3-16 % slower in two pairs,
        # the plain code as slow in a third run), so such an arm keeps the plain method its numbers were measured with.
        return traced_once(self.plant, ClosedLoop._evaluate, _evaluate_jit)(self, t, x)

    def _evaluate(self, t, x):
        n = self.n
        q, qd, s = x[:n], x[n : 2 * n], x[2 * n :]
        ref = self.reference(t)
        out = self.controller(t, q, qd, s, ref, self.saturation)
        u = self.actuator(out.v)
        qdd = self.plant.forward_dynamics(q, qd, u + self.disturbance(t))
        xdot = jnp.concatenate([qd, qdd, out.state_dot])
        theta_hat, eta = self.controller.adaptive_signals(s, n)
        signals = dict(
            q=q, qd=qd, q_ref=ref[0], u=u, v=out.v, z1=q - ref[0], z2=out.z2, eta=eta, theta_hat=theta_hat
        )
        return xdot, signals

    def vector_field(self, t, x):
        """dx/dt, (2n + m,)."""
        return self.evaluate(t, x)[0]

    def signals(self, t, x) -> dict[str, Array]:
        """The derived signals saved with every trajectory (see `Trajectory`)."""
        return self.evaluate(t, x)[1]


_evaluate_jit = eqx.filter_jit(ClosedLoop._evaluate)


def traced_once(plant: AbstractManipulator, plain, jitted):
    """What a program calls for `plant`: `jitted` (`plain` under eqx.filter_jit, traced once per input shape) for an
    arm with closed-form dynamics, `plain` otherwise (ClosedLoop.evaluate says why)."""
    return jitted if plant.closed_form else plain


def paper_closed_loop(
    controller: str = "sfftac",
    gains=None,
    *,
    disturbance: bool = True,
    saturation: bool = True,
) -> ClosedLoop:
    """The paper's two-link example (Section IV) under any registered controller: the "two-link" robot's
    loop (`sfftac_jax.robots`, which this module cannot import at its top: the robots build on ClosedLoop).

    `gains`: the controller's parameters (default its defaults). Another controller's parameters (e.g.
    SFFTACGains given to NSFTSMC) lend it only their u_max, so that the controllers of a comparison share one
    actuator limit (as the paper's comparison does).
    """
    from .robots import get_robot

    return get_robot("two-link").closed_loop(controller, gains, disturbance=disturbance, saturation=saturation)
