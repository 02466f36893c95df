"""What a controller provides to the closed loop."""

import abc

import equinox as eqx
from jaxtyping import Array, ArrayLike, Float

from ..plant import AbstractManipulator


class ControlOutput(eqx.Module):
    """One evaluation of a control law.

    v: (n,) commanded torque before saturation [N m]; theta_hat_dot: () and eta_dot: (n,) the
    controller's own state derivatives (zero for a controller without that state); z2: (n,) the
    controller's second error signal (SFFTAC: z2 of eq. 20; NSFTSMC: the sliding variable S).
    """

    v: Float[Array, " n"]
    theta_hat_dot: Float[Array, ""]
    eta_dot: Float[Array, " n"]
    z2: Float[Array, " n"]


class AbstractController(eqx.Module):
    """A tracking controller that sees only the nominal model and the measured state.

    Every controller carries the closed loop's controller state (theta_hat, eta), so that all
    rollouts share one state layout [q, qd, theta_hat, eta] of size 3n + 1.
    """

    nominal: eqx.AbstractVar[AbstractManipulator]

    @property
    @abc.abstractmethod
    def u_max(self) -> ArrayLike:
        """Actuator limit [N m], scalar or (n,): the same saturation for every controller."""

    @abc.abstractmethod
    def __call__(
        self,
        t: Float[Array, ""],
        q: Float[Array, " n"],
        qd: Float[Array, " n"],
        theta_hat: Float[Array, ""],
        eta: Float[Array, " n"],
        ref: tuple[Array, Array, Array],
        saturation: bool,
    ) -> ControlOutput:
        """The control law at time t; `ref` is (q_d, qd_d, qdd_d); `saturation` says whether the
        actuator clips at u_max (a controller that compensates saturation needs to know)."""
