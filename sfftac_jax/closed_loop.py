"""The closed loop: true plant + disturbance + saturation + a controller that knows the nominal plant.

State layout (docs/equations.md), size 3n + 1: x = [q (n), qd (n), theta_hat (1), eta (n)].
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .controllers import NSFTSMC, SFFTAC, AbstractController
from .disturbance import PaperDisturbance
from .gains import NSFTSMCParams, SFFTACGains
from .plant import AbstractManipulator, paper_nominal_arm, paper_true_arm
from .reference import PaperReference


def unpack(x: Float[Array, " 3n+1"], n: int):
    """(q, qd, theta_hat, eta) from the flat closed-loop state."""
    return x[:n], x[n : 2 * n], x[2 * n], x[2 * n + 1 :]


def initial_state(x0: Float[Array, " 2n"]) -> Float[Array, " 3n+1"]:
    """[q(0), qd(0)] extended with theta_hat(0) = 0 and eta(0) = 0."""
    n = x0.shape[-1] // 2
    return jnp.concatenate([x0, jnp.zeros(n + 1, dtype=x0.dtype)])


class ClosedLoop(eqx.Module):
    """M(q) qdd + C qd + G = sat(v) + d(t), v from `controller` (which sees only nominal M0, C0, G0)."""

    plant: AbstractManipulator
    controller: AbstractController
    reference: eqx.Module  # t -> (q_d, qd_d, qdd_d): PaperReference or reference.ExponentialReference
    disturbance: eqx.Module  # t -> d(t), with a `scale`: PaperDisturbance or disturbance.JointDisturbance
    saturation: bool = eqx.field(static=True, default=True)
    n: int = eqx.field(static=True, default=2)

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
        q, qd, theta_hat, eta = unpack(x, self.n)
        ref = self.reference(t)
        out = self.controller(t, q, qd, theta_hat, eta, ref, self.saturation)
        u = self.actuator(out.v)
        qdd = self.plant.forward_dynamics(q, qd, u + self.disturbance(t))
        xdot = jnp.concatenate([qd, qdd, out.theta_hat_dot[None], out.eta_dot])
        signals = dict(
            q=q, qd=qd, q_ref=ref[0], u=u, v=out.v, z1=q - ref[0], z2=out.z2, eta=eta, theta_hat=theta_hat
        )
        return xdot, signals

    def vector_field(self, t, x):
        """dx/dt, (3n + 1,)."""
        return self.evaluate(t, x)[0]

    def signals(self, t, x) -> dict[str, Array]:
        """The derived signals saved with every trajectory (see `Trajectory`)."""
        return self.evaluate(t, x)[1]


def paper_closed_loop(
    controller: str = "sfftac",
    gains: SFFTACGains | None = None,
    *,
    disturbance: bool = True,
    saturation: bool = True,
) -> ClosedLoop:
    """The paper's two-link example (Section IV) with SFFTAC or NSFTSMC.

    For NSFTSMC only `gains.u_max` is used, so that both controllers share one actuator limit.
    """
    gains = SFFTACGains() if gains is None else gains
    nominal = paper_nominal_arm()
    if controller == "sfftac":
        ctrl = SFFTAC(gains=gains, nominal=nominal)
    elif controller == "nsftsmc":
        ctrl = NSFTSMC(params=NSFTSMCParams(u_max=gains.u_max), nominal=nominal)
    else:
        raise ValueError(f"unknown controller {controller!r}; choose 'sfftac' or 'nsftsmc'")
    return ClosedLoop(
        plant=paper_true_arm(),
        controller=ctrl,
        reference=PaperReference(),
        disturbance=PaperDisturbance(scale=1.0 if disturbance else 0.0),
        saturation=saturation,
    )
