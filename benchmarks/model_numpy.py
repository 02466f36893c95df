"""The paper's SFFTAC closed loop written the way a user would for SciPy: a NumPy vector field.

An independent implementation of `sfftac_jax.closed_loop.ClosedLoop.vector_field` for the paper's
loop (disturbance and saturation on), with matrices built by `np.array` and solved by
`np.linalg.solve`, integrated one initial state at a time by `scipy.integrate.solve_ivp`.
`loop_parameters` reads every number from a `ClosedLoop`, so that the three implementations
compared in `side_by_side` simulate the same system.
"""

import numpy as np

from sfftac_jax.closed_loop import ClosedLoop
from sfftac_jax.gains import GAIN_KEYS

ARM_KEYS = ("l1", "l2", "m1", "m2", "J1", "J2", "g")


def loop_parameters(loop: ClosedLoop) -> np.ndarray:
    """(33,) float64: the 19 gains (GAIN_KEYS order), the true arm and the nominal arm (ARM_KEYS order)."""
    ctrl = loop.controller
    gains = [float(getattr(ctrl.gains, k)) for k in GAIN_KEYS]
    true = [float(getattr(loop.plant, k)) for k in ARM_KEYS]
    nominal = [float(getattr(ctrl.nominal, k)) for k in ARM_KEYS]
    if float(loop.disturbance.scale) != 1.0 or not loop.saturation:
        raise ValueError("the NumPy and Numba models implement the paper's loop with disturbance and saturation on")
    return np.array(gains + true + nominal, dtype=np.float64)


def sig(x, p):
    return np.sign(x) * np.abs(x) ** p


def arm_terms(arm, q, qd):
    """M (2, 2), C qd (2,), G (2,) of the two-link arm with parameters arm = (l1, l2, m1, m2, J1, J2, g)."""
    l1, l2, m1, m2, J1, J2, g = arm
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    m12 = m2 * l2**2 + m2 * l1 * l2 * c2
    M = np.array([[(m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2 + J1, m12], [m12, m2 * l2**2 + J2]])
    h = m2 * l1 * l2 * s2
    C = np.array([[-h * qd[1], -h * (qd[0] + qd[1])], [h * qd[0], 0.0]])
    g2 = m2 * l2 * g * np.cos(q[0] + q[1])
    G = np.array([(m1 + m2) * l1 * g * np.cos(q[0]) + g2, g2])
    return M, C @ qd, G


def vector_field(t, x, P):
    """dx/dt (7,) of the closed loop at time t, state x (7,) = [q, qd, theta_hat, eta]."""
    k1, k2, k3, l1, l2, l3, g1, g2, c1, c2, c3, c4, w1, w2, s1, s2, s3, s4, umax = P[:19]
    true_arm, nominal_arm = P[19:26], P[26:33]
    q, qd, th, eta = x[0:2], x[2:4], x[4], x[5:7]

    e1, e4 = np.exp(-t), np.exp(-4 * t)
    q_d = np.array([1.25 - 1.4 * e1 + 0.35 * e4, 1.25 + e1 - 0.25 * e4])
    qd_d = np.array([1.4 * e1 - 1.4 * e4, -e1 + e4])
    qdd_d = np.array([-1.4 * e1 + 5.6 * e4, e1 - 4 * e4])

    z1 = q - q_d
    abar = k1 * z1 + k2 * sig(z1, g1) + k3 * sig(z1, g2)
    alpha = -(abar**2) * z1 / np.sqrt(z1**2 * abar**2 + w1**2)
    z2 = qd - alpha - qd_d - eta

    M0, C0qd, G0 = arm_terms(nominal_arm, q, qd)
    F = np.linalg.solve(M0, -C0qd - G0) - qdd_d
    Phi = s1 / (s2 + np.exp(-np.concatenate([q, qd]) / s3)) + s4
    PhiPhi = Phi @ Phi
    vbar = l1 * z2 + l2 * sig(z2, g1) + l3 * sig(z2, g2) + F + th * PhiPhi * z2 / (2 * c1**2) + eta
    rho = vbar**2 * z2 / np.sqrt(z2**2 * vbar**2 + w2**2)
    v = -M0 @ rho
    eta_dot = -eta + np.linalg.solve(M0, umax * np.tanh(v / umax) - v)
    th_dot = c2 * np.sum(z2**2) * PhiPhi / (2 * c1**2) - c3 * th - c4 * sig(th, g2)

    u = np.clip(v, -umax, umax)
    d = 0.5 * np.sin(200 * np.pi * t) + np.array([2 * np.sin(t), np.cos(2 * t)])
    M, Cqd, G = arm_terms(true_arm, q, qd)
    qdd = np.linalg.solve(M, u + d - Cqd - G)
    return np.concatenate([qd, qdd, [th_dot], eta_dot])


def solve_ivp_final_states(x0s, P, t1, method="DOP853", rtol=1e-8, atol=1e-8):
    """Final states (B, 7) and the solvers' RHS evaluation counts (B,), one solve_ivp call per row of x0s (B, 4)."""
    from scipy.integrate import solve_ivp

    finals, nfev = [], []
    for x0 in np.asarray(x0s, dtype=np.float64):
        y0 = np.concatenate([x0, np.zeros(3)])
        sol = solve_ivp(vector_field, (0.0, t1), y0, method=method, rtol=rtol, atol=atol, args=(P,))
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp failed from x0 = {x0.tolist()}: {sol.message}")
        finals.append(sol.y[:, -1])
        nfev.append(sol.nfev)
    return np.array(finals), np.array(nfev)
