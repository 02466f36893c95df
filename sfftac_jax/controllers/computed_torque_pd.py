"""Computed-torque PD on the nominal model: the classic baseline a tuned nonlinear controller must beat.

    v = M0(q) (qdd_d - kp e - kd ed) + C0(q, qd) qd + G0(q),   e = q - q_d,   u = sat(v)

On the nominal plant without disturbance or saturation every joint's error obeys e'' + kd e' + kp e = 0
(critically damped at the defaults, kd^2 = 4 kp, double pole at -5 rad/s). One kp and one kd for every
joint: the law is in joint accelerations, so M0 already scales each joint. No own state.
"""

import equinox as eqx
from jaxtyping import ArrayLike

from ..parameters import POSITIVE
from ..plant import AbstractManipulator
from .base import AbstractController, ControlOutput


class PDParams(eqx.Module):
    """kp [1/s^2], kd [1/s]: gains on the joint-acceleration error; u_max [N m]."""

    kp: ArrayLike = 25.0
    kd: ArrayLike = 10.0
    u_max: ArrayLike = 30.0


class ComputedTorquePD(AbstractController):
    params: PDParams
    nominal: AbstractManipulator

    name = "ct-pd"
    label = "computed-torque PD"
    params_class = PDParams
    admissible = {"kp": POSITIVE, "kd": POSITIVE, "u_max": POSITIVE}
    tunable = ("kp", "kd")

    def __call__(self, t, q, qd, s, ref, saturation):
        p = self.params
        q_d, qd_d, qdd_d = ref
        e, ed = q - q_d, qd - qd_d
        M0 = self.nominal.mass_matrix(q)
        v = self.nominal.mass_times(M0, qdd_d - p.kp * e - p.kd * ed) + self.nominal.bias(q, qd)
        return ControlOutput(v=v, state_dot=s, z2=ed)
