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
def _control(t, q1, q2, qd1, qd2, th, eta1, eta2, cq1, cq2, sq2, cq12, P):
    """SFFTAC's law at the state it is given: (u1, u2, theta_hat', eta1', eta2'), u saturated; cq1, cq2, sq2,
    cq12 = cos q1, cos q2, sin q2, cos(q1 + q2) of that state (shared with the plant in the continuous loop)."""
    k1, k2, k3, l1, l2, l3, g1, g2, c1, c2, c3, c4, w1, w2, s1, s2, s3, s4, umax = P[:19]
    b1, b2, bm1, bm2, bJ1, bJ2, bg = P[26:33]  # nominal arm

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
    return u1, u2, th_d, eta_d1, eta_d2


@numba.njit(cache=True, fastmath=False)
def _plant(t, qd1, qd2, u1, u2, cq1, cq2, sq2, cq12, P):
    """(qdd1, qdd2) of the true arm under the torque u plus the disturbance d(t); the trig of q as in _control."""
    a1, a2, am1, am2, aJ1, aJ2, ag = P[19:26]  # true arm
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
    return (m22 * t1 - m12 * t2) / det, (m11 * t2 - m12 * t1) / det


@numba.njit(cache=True, fastmath=False)
def vector_field(t, x, P, out):
    """dx/dt of the closed loop into `out` (7,); x (7,) = [q, qd, theta_hat, eta]; P from `loop_parameters`."""
    q1, q2, qd1, qd2 = x[0], x[1], x[2], x[3]
    cq1, cq2, sq2, cq12 = math.cos(q1), math.cos(q2), math.sin(q2), math.cos(q1 + q2)
    u1, u2, th_d, eta_d1, eta_d2 = _control(t, q1, q2, qd1, qd2, x[4], x[5], x[6], cq1, cq2, sq2, cq12, P)
    qdd1, qdd2 = _plant(t, qd1, qd2, u1, u2, cq1, cq2, sq2, cq12, P)
    out[0] = qd1
    out[1] = qd2
    out[2] = qdd1
    out[3] = qdd2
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


@numba.njit(cache=True, fastmath=False)
def _plant_rhs(t, y0, y1, y2, y3, u1, u2, P):
    """d/dt [q, qd] of the true arm with the torque u held (the digital loop between samples)."""
    qdd1, qdd2 = _plant(t, y2, y3, u1, u2, math.cos(y0), math.cos(y1), math.sin(y1), math.cos(y0 + y1), P)
    return y2, y3, qdd1, qdd2


@numba.njit(cache=True, fastmath=False)
def _digital_one(x0, eps, P, rate, substeps, per_save, noise_q, noise_qd, qs):
    """One rollout of the digital loop of docs/digital.md (no delay, measured velocity, forward Euler adaptive
    states, the plant by `substeps` RK4 steps per sample) from x0 (4,); eps (K + 1, 2, 2): the standard normal
    draws of samples 0..K ([k, 0] for q, [k, 1] for qd). Writes q on the save grid (every `per_save` samples)
    into qs and returns the torque variation sum_k>=1 |u_k - u_k-1|_1 (not yet divided by t1)."""
    ts = 1.0 / rate
    dt = ts / substeps
    y0, y1, y2, y3 = x0[0], x0[1], x0[2], x0[3]
    th = 0.0
    e1 = 0.0
    e2 = 0.0
    uh1 = 0.0
    uh2 = 0.0
    tv = 0.0
    n_samples = eps.shape[0] - 1
    for k in range(n_samples + 1):
        t = k * ts
        if k % per_save == 0:
            qs[k // per_save, 0] = y0
            qs[k // per_save, 1] = y1
        m0 = y0 + noise_q * eps[k, 0, 0]
        m1 = y1 + noise_q * eps[k, 0, 1]
        m2 = y2 + noise_qd * eps[k, 1, 0]
        m3 = y3 + noise_qd * eps[k, 1, 1]
        u1, u2, th_d, ed1, ed2 = _control(t, m0, m1, m2, m3, th, e1, e2, math.cos(m0), math.cos(m1), math.sin(m1),
                                          math.cos(m0 + m1), P)
        th += ts * th_d
        e1 += ts * ed1
        e2 += ts * ed2
        if k > 0:
            tv += abs(u1 - uh1) + abs(u2 - uh2)
        uh1 = u1
        uh2 = u2
        if k == n_samples:
            break
        for i in range(substeps):
            s = t + i * dt
            a0, a1, a2, a3 = _plant_rhs(s, y0, y1, y2, y3, u1, u2, P)
            b0, b1, b2, b3 = _plant_rhs(s + 0.5 * dt, y0 + 0.5 * dt * a0, y1 + 0.5 * dt * a1, y2 + 0.5 * dt * a2,
                                        y3 + 0.5 * dt * a3, u1, u2, P)
            c0, c1, c2, c3 = _plant_rhs(s + 0.5 * dt, y0 + 0.5 * dt * b0, y1 + 0.5 * dt * b1, y2 + 0.5 * dt * b2,
                                        y3 + 0.5 * dt * b3, u1, u2, P)
            d0, d1, d2, d3 = _plant_rhs(s + dt, y0 + dt * c0, y1 + dt * c1, y2 + dt * c2, y3 + dt * c3, u1, u2, P)
            y0 += dt / 6.0 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            y1 += dt / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            y2 += dt / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            y3 += dt / 6.0 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
    return tv


@numba.njit(cache=True, parallel=True)
def digital_batch(x0s, eps, P, rate, substeps, per_save, noise_q, noise_qd):
    """(q on the save grid (B, N, 2), torque variation sums (B,)) of the digital rollouts from x0s (B, 4) with
    the draws eps (B, K + 1, 2, 2), in parallel over the rows (see `_digital_one`)."""
    B = x0s.shape[0]
    qs = np.empty((B, (eps.shape[1] - 1) // per_save + 1, 2))
    tv = np.empty(B)
    for b in numba.prange(B):
        tv[b] = _digital_one(x0s[b], eps[b], P, rate, substeps, per_save, noise_q, noise_qd, qs[b])
    return qs, tv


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
