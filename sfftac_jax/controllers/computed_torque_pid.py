"""Computed-torque PID on the nominal model, with back-calculation anti-windup under saturation.

    v = M0(q) (qdd_d - kp e - kd ed - ki s) + C0(q, qd) qd + G0(q),   u = sat(v) = clip(v, -u_max, u_max)
    s' = e - (kaw / ki) M0(q)^-1 (u - v)

s (n) is the integral of e, the controller's own state. The integral's acceleration a = -ki s moves as
-ki e + kaw M0^-1 (u - v): while the actuator clips, the second term pulls a back toward the torque the
actuator can give, at rate kaw, so the integral does not wind up (Astrom and Hagglund's back-calculation,
in joint accelerations). Without saturation u = v and s is a plain integral. The defaults put the
nominal, unsaturated error dynamics e''' + kd e'' + kp e' + ki e = 0 at a triple pole at -4 rad/s.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import ArrayLike

from ..parameters import POSITIVE
from ..plant import AbstractManipulator
from .base import AbstractController, ControlOutput


class PIDParams(eqx.Module):
    """kp [1/s^2], kd [1/s], ki [1/s^3], kaw [1/s] (anti-windup rate); u_max [N m]."""

    kp: ArrayLike = 48.0
    kd: ArrayLike = 12.0
    ki: ArrayLike = 64.0
    kaw: ArrayLike = 2.0
    u_max: ArrayLike = 30.0


class ComputedTorquePID(AbstractController):
    params: PIDParams
    nominal: AbstractManipulator

    name = "ct-pid"
    label = "computed-torque PID"
    params_class = PIDParams
    admissible = {"kp": POSITIVE, "kd": POSITIVE, "ki": POSITIVE, "kaw": POSITIVE, "u_max": POSITIVE}
    tunable = ("kp", "kd", "ki", "kaw")

    def state_size(self, n):
        return n

    def __call__(self, t, q, qd, s, ref, saturation):
        p = self.params
        q_d, qd_d, qdd_d = ref
        e, ed = q - q_d, qd - qd_d
        M0 = self.nominal.mass_matrix(q)
        v = self.nominal.mass_times(M0, qdd_d - p.kp * e - p.kd * ed - p.ki * s) + self.nominal.bias(q, qd)
        s_dot = e
        if saturation:
            u = jnp.clip(v, -p.u_max, p.u_max)
            s_dot = e - (p.kaw / p.ki) * self.nominal.solve_mass(M0, u - v)
        return ControlOutput(v=v, state_dot=s_dot, z2=ed)
