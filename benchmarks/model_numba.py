"""The paper's SFFTAC closed loop as scalar Numba code, and a fixed-step RK4 loop parallel over states.

This is the hand-compiled program a user would otherwise write: every quantity a float, the 2x2
algebra by hand, one `prange` iteration per initial state. It is an independent implementation
of `sfftac_jax.closed_loop.ClosedLoop.vector_field` for the paper's loop (disturbance and saturation
on); `tests/test_benchmarks_smoke.py` checks that the two agree at random states.
"""

import math

import numba
import numpy as np


@numba.njit(cache=True, fastmath=False)
def _sig(x, p):
    if x > 0.0:
        return x**p
    if x < 0.0:
        return -((-x) ** p)
    return 0.0


@numba.njit(cache=True, fastmath=False)
def vector_field(t, x, P, out):
    """dx/dt of the closed loop into `out` (7,); x (7,) = [q, qd, theta_hat, eta]; P from `loop_parameters`."""
    k1, k2, k3, l1, l2, l3, g1, g2, c1, c2, c3, c4, w1, w2, s1, s2, s3, s4, umax = P[:19]
    a1, a2, am1, am2, aJ1, aJ2, ag = P[19:26]  # true arm
    b1, b2, bm1, bm2, bJ1, bJ2, bg = P[26:33]  # nominal arm
    q1, q2, qd1, qd2, th, eta1, eta2 = x[0], x[1], x[2], x[3], x[4], x[5], x[6]

    e1 = math.exp(-t)
    e4 = math.exp(-4.0 * t)
    r1 = 1.25 - 1.4 * e1 + 0.35 * e4
    r2 = 1.25 + e1 - 0.25 * e4
    rd1 = 1.4 * e1 - 1.4 * e4
    rd2 = -e1 + e4
    rdd1 = -1.4 * e1 + 5.6 * e4
    rdd2 = e1 - 4.0 * e4

    z11 = q1 - r1
    z12 = q2 - r2
    ab1 = k1 * z11 + k2 * _sig(z11, g1) + k3 * _sig(z11, g2)
    ab2 = k1 * z12 + k2 * _sig(z12, g1) + k3 * _sig(z12, g2)
    al1 = -ab1 * ab1 * z11 / math.sqrt(z11 * z11 * ab1 * ab1 + w1 * w1)
    al2 = -ab2 * ab2 * z12 / math.sqrt(z12 * z12 * ab2 * ab2 + w1 * w1)
    z21 = qd1 - al1 - rd1 - eta1
    z22 = qd2 - al2 - rd2 - eta2

    cq2 = math.cos(q2)
    sq2 = math.sin(q2)
    cq1 = math.cos(q1)
    cq12 = math.cos(q1 + q2)

    # nominal M0, C0 qd, G0
    n12 = bm2 * b2 * b2 + bm2 * b1 * b2 * cq2
    n11 = (bm1 + bm2) * b1 * b1 + bm2 * b2 * b2 + 2.0 * bm2 * b1 * b2 * cq2 + bJ1
    n22 = bm2 * b2 * b2 + bJ2
    nh = bm2 * b1 * b2 * sq2
    nc1 = -nh * qd2 * qd1 - nh * (qd1 + qd2) * qd2
    nc2 = nh * qd1 * qd1
    ng2 = bm2 * b2 * bg * cq12
    ng1 = (bm1 + bm2) * b1 * bg * cq1 + ng2
    ndet = n11 * n22 - n12 * n12
    f1 = -nc1 - ng1
    f2 = -nc2 - ng2
    F1 = (n22 * f1 - n12 * f2) / ndet - rdd1
    F2 = (n11 * f2 - n12 * f1) / ndet - rdd2

    pp = 0.0
    for Z in (q1, q2, qd1, qd2):
        phi = s1 / (s2 + math.exp(-Z / s3)) + s4
        pp += phi * phi
    adapt = th * pp / (2.0 * c1 * c1)
    vb1 = l1 * z21 + l2 * _sig(z21, g1) + l3 * _sig(z21, g2) + F1 + adapt * z21 + eta1
    vb2 = l1 * z22 + l2 * _sig(z22, g1) + l3 * _sig(z22, g2) + F2 + adapt * z22 + eta2
    rho1 = vb1 * vb1 * z21 / math.sqrt(z21 * z21 * vb1 * vb1 + w2 * w2)
    rho2 = vb2 * vb2 * z22 / math.sqrt(z22 * z22 * vb2 * vb2 + w2 * w2)
    v1 = -(n11 * rho1 + n12 * rho2)
    v2 = -(n12 * rho1 + n22 * rho2)
    dg1 = umax * math.tanh(v1 / umax) - v1
    dg2 = umax * math.tanh(v2 / umax) - v2
    eta_d1 = -eta1 + (n22 * dg1 - n12 * dg2) / ndet
    eta_d2 = -eta2 + (n11 * dg2 - n12 * dg1) / ndet
    th_d = c2 * (z21 * z21 + z22 * z22) * pp / (2.0 * c1 * c1) - c3 * th - c4 * _sig(th, g2)

    u1 = min(max(v1, -umax), umax)
    u2 = min(max(v2, -umax), umax)
    hf = 0.5 * math.sin(200.0 * math.pi * t)
    d1 = hf + 2.0 * math.sin(t)
    d2 = hf + math.cos(2.0 * t)

    # true M, C qd, G
    m12 = am2 * a2 * a2 + am2 * a1 * a2 * cq2
    m11 = (am1 + am2) * a1 * a1 + am2 * a2 * a2 + 2.0 * am2 * a1 * a2 * cq2 + aJ1
    m22 = am2 * a2 * a2 + aJ2
    h = am2 * a1 * a2 * sq2
    cc1 = -h * qd2 * qd1 - h * (qd1 + qd2) * qd2
    cc2 = h * qd1 * qd1
    gg2 = am2 * a2 * ag * cq12
    gg1 = (am1 + am2) * a1 * ag * cq1 + gg2
    det = m11 * m22 - m12 * m12
    t1 = u1 + d1 - cc1 - gg1
    t2 = u2 + d2 - cc2 - gg2

    out[0] = qd1
    out[1] = qd2
    out[2] = (m22 * t1 - m12 * t2) / det
    out[3] = (m11 * t2 - m12 * t1) / det
    out[4] = th_d
    out[5] = eta_d1
    out[6] = eta_d2


@numba.njit(cache=True)
def _rk4_one(x0, P, t1, n_steps, x):
    """Integrate one state (7,) in place from 0 to t1 with n_steps classic RK4 steps."""
    dt = t1 / n_steps
    k1 = np.empty(7)
    k2 = np.empty(7)
    k3 = np.empty(7)
    k4 = np.empty(7)
    tmp = np.empty(7)
    for j in range(7):
        x[j] = x0[j]
    for i in range(n_steps):
        t = i * dt
        vector_field(t, x, P, k1)
        for j in range(7):
            tmp[j] = x[j] + 0.5 * dt * k1[j]
        vector_field(t + 0.5 * dt, tmp, P, k2)
        for j in range(7):
            tmp[j] = x[j] + 0.5 * dt * k2[j]
        vector_field(t + 0.5 * dt, tmp, P, k3)
        for j in range(7):
            tmp[j] = x[j] + dt * k3[j]
        vector_field(t + dt, tmp, P, k4)
        for j in range(7):
            x[j] += dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])


@numba.njit(cache=True, parallel=True)
def rk4_batch(x0s, P, t1, n_steps):
    """Final states (B, 7) of the rollouts from x0s (B, 7), in parallel over the rows."""
    out = np.empty_like(x0s)
    for b in numba.prange(x0s.shape[0]):
        _rk4_one(x0s[b], P, t1, n_steps, out[b])
    return out


def lsoda_final_states(x0s, P, t1, rtol=1e-8, atol=1e-8):
    """Final states (B, 7) and per-rollout steps, RHS calls and Jacobians (B,) of SciPy's LSODA (`odeint`, the
    Fortran ODEPACK code) with this module's compiled vector field, one row of x0s (B, 7) at a time."""
    from scipy.integrate import odeint

    out = np.empty(7)

    def rhs(x, t):
        vector_field(t, x, P, out)
        return out.copy()

    finals, nst, nfe, nje = [], [], [], []
    for x0 in np.asarray(x0s, dtype=np.float64):
        y, info = odeint(rhs, x0, [0.0, t1], rtol=rtol, atol=atol, mxstep=10_000_000, full_output=True)
        if info["message"] != "Integration successful.":
            raise RuntimeError(f"LSODA failed from x0 = {x0.tolist()}: {info['message']}")
        finals.append(y[-1])
        nst.append(int(info["nst"][-1]))
        nfe.append(int(info["nfe"][-1]))
        nje.append(int(info["nje"][-1]))
    return np.array(finals), np.array(nst), np.array(nfe), np.array(nje)
