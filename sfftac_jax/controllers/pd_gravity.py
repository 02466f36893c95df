"""PD plus gravity compensation on the nominal model: the simplest model-based law used on real arms.

    v = -kp e - kd ed + G0(q),   e = q - q_d

Torque gains [N m / rad], [N m s / rad], one each for every joint; no inertia or Coriolis model and no
feedforward of qdd_d, so it leaves a tracking error on a moving reference (the price of its simplicity).
No own state.
"""

import equinox as eqx
from jaxtyping import ArrayLike

from ..parameters import POSITIVE
from ..plant import AbstractManipulator
from .base import AbstractController, ControlOutput


class PDGravityParams(eqx.Module):
    """kp [N m / rad], kd [N m s / rad]; u_max [N m]."""

    kp: ArrayLike = 100.0
    kd: ArrayLike = 20.0
    u_max: ArrayLike = 30.0


class PDGravity(AbstractController):
    params: PDGravityParams
    nominal: AbstractManipulator

    name = "pd-gravity"
    label = "PD + gravity compensation"
    params_class = PDGravityParams
    admissible = {"kp": POSITIVE, "kd": POSITIVE, "u_max": POSITIVE}
    tunable = ("kp", "kd")

    def __call__(self, t, q, qd, s, ref, saturation):
        p = self.params
        q_d, qd_d, _ = ref
        e, ed = q - q_d, qd - qd_d
        v = -p.kp * e - p.kd * ed + self.nominal.gravity(q)
        return ControlOutput(v=v, state_dot=s, z2=ed)
