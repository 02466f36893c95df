"""An independent plain-NumPy model of both closed loops, for checking the JAX simulator.

Written from docs/equations.md and the paper (eq. 1-3, 20-23, 34-39, 55-59) and importing nothing from
sfftac_jax, so that a shared mistake would have to be made twice. It favours plainness over
speed, except that the 2x2 algebra is spelled out (a per-call LAPACK dispatch would dominate
the SciPy solves, which count toward the test budget).

State layout as in the package: x = [q1, q2, qd1, qd2, theta_hat, eta1, eta2].
"""

import numpy as np
from scipy.integrate import solve_ivp

N_JOINTS = 2

# Two-link arm of Section IV (eq. 55-57); the controller knows only the nominal masses.
L1, L2, J1, J2, GRAVITY = 1.0, 0.8, 5.0, 5.0, 9.8
TRUE_MASSES = (1.5, 0.5)
NOMINAL_MASSES = (1.2, 0.4)
U_MAX = 30.0

PAPER_GAINS = dict(
    k1=1.0, k2=2.0, k3=2.0, lambda1=1.0, lambda2=2.0, lambda3=2.0, gamma1=5 / 9, gamma2=7 / 5,
    c1=1.0, c2=0.5, c3=1.0, c4=1.0, varpi1=1e-3, varpi2=1e-3,
    sigma1=6.0, sigma2=8.0, sigma3=12.0, sigma4=0.1, u_max=U_MAX,
)  # fmt: skip
"""Section IV's SFFTAC gains (the keys of the gains JSON)."""

NSFTSMC_PARAMS = dict(Gamma1=2.0, Gamma2=5 / 3, b0=2.0, b1=0.5, b2=0.3, zeta1=1.0, zeta2=2.0, delta=0.01)
"""Eq. (58)-(59) and the text after them."""


def sig(x, p):
    """|x|^p sgn(x), elementwise (Definition 1); 0 at x = 0."""
    return np.sign(x) * np.abs(x) ** p


def mass_matrix(q, masses):
    """M(q), (2, 2), eq. (57)."""
    m1, m2 = masses
    c = np.cos(q[1])
    m12 = m2 * L2**2 + m2 * L1 * L2 * c
    return np.array([[(m1 + m2) * L1**2 + m2 * L2**2 + 2 * m2 * L1 * L2 * c + J1, m12], [m12, m2 * L2**2 + J2]])


def coriolis(q, qd, masses):
    """C(q, qd), (2, 2), eq. (57)."""
    h = masses[1] * L1 * L2 * np.sin(q[1])
    return np.array([[-h * qd[1], -h * (qd[0] + qd[1])], [h * qd[0], 0.0]])


def gravity(q, masses):
    """G(q), (2,), eq. (57); q measured from the horizontal."""
    m1, m2 = masses
    g2 = m2 * L2 * GRAVITY * np.cos(q[0] + q[1])
    return np.array([(m1 + m2) * L1 * GRAVITY * np.cos(q[0]) + g2, g2])


def potential_energy(q, masses=TRUE_MASSES):
    """P(q) with dP/dq = G(q): the heights of the two link masses times their weights."""
    m1, m2 = masses
    return (m1 + m2) * L1 * GRAVITY * np.sin(q[0]) + m2 * L2 * GRAVITY * np.sin(q[0] + q[1])


def inv2(M):
    """The inverse of a 2x2 matrix by its adjugate."""
    return np.array([[M[1, 1], -M[0, 1]], [-M[1, 0], M[0, 0]]]) / (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0])


def spectral_norm_sym2(A):
    """||A||_2 of a symmetric 2x2 matrix: its eigenvalue of largest modulus, in absolute value."""
    mean, half_gap = 0.5 * (A[0, 0] + A[1, 1]), np.hypot(0.5 * (A[0, 0] - A[1, 1]), A[0, 1])
    return max(abs(mean + half_gap), abs(mean - half_gap))


def reference(t):
    """(q_d, qd_d, qdd_d), each (2,): q1d = 1.25 - 1.4 e^-t + 0.35 e^-4t, q2d = 1.25 + e^-t - 0.25 e^-4t."""
    a, b = np.exp(-t), np.exp(-4 * t)
    return (
        np.array([1.25 - 1.4 * a + 0.35 * b, 1.25 + a - 0.25 * b]),
        np.array([1.4 * a - 1.4 * b, -a + b]),
        np.array([-1.4 * a + 5.6 * b, a - 4 * b]),
    )


def disturbance(t):
    """d(t), (2,): d1 = 0.5 sin(200 pi t) + 2 sin t, d2 = 0.5 sin(200 pi t) + cos 2t."""
    hf = 0.5 * np.sin(200 * np.pi * t)
    return np.array([hf + 2 * np.sin(t), hf + np.cos(2 * t)])


def sat(v, u_max):
    """Eq. (2): sgn(v_i) u_max where |v_i| >= u_max, v_i otherwise."""
    return np.where(np.abs(v) >= u_max, np.sign(v) * u_max, v)


def sfftac_law(t, x, gains=PAPER_GAINS, saturation=True):
    """SFFTAC at (t, x): dict with v, z1, z2, theta_hat_dot, eta_dot and the intermediate
    abar, alpha, vbar, rho (each (2,)), with the signs of docs/equations.md."""
    g = gains
    q, qd, theta_hat, eta = x[:2], x[2:4], x[4], x[5:7]
    q_d, qd_d, qdd_d = reference(t)

    z1 = q - q_d
    abar = g["k1"] * z1 + g["k2"] * sig(z1, g["gamma1"]) + g["k3"] * sig(z1, g["gamma2"])  # eq. (23)
    alpha = -(abar**2) * z1 / np.sqrt(z1**2 * abar**2 + g["varpi1"] ** 2)  # eq. (22)
    z2 = qd - alpha - qd_d - eta

    M0 = mass_matrix(q, NOMINAL_MASSES)
    M0_inv = inv2(M0)
    F = M0_inv @ (-coriolis(q, qd, NOMINAL_MASSES) @ qd - gravity(q, NOMINAL_MASSES)) - qdd_d
    Z = np.concatenate([q, qd])
    Phi = g["sigma1"] / (g["sigma2"] + np.exp(-Z / g["sigma3"])) + g["sigma4"]  # eq. (34)
    PhiPhi = Phi @ Phi
    vbar = (  # eq. (37), chi = diag(Phi^T Phi, ...)
        g["lambda1"] * z2
        + g["lambda2"] * sig(z2, g["gamma1"])
        + g["lambda3"] * sig(z2, g["gamma2"])
        + F
        + theta_hat * PhiPhi * z2 / (2 * g["c1"] ** 2)
        + eta
    )
    rho = vbar**2 * z2 / np.sqrt(z2**2 * vbar**2 + g["varpi2"] ** 2)  # eq. (36) without the printed minus
    v = -M0 @ rho  # eq. (35)

    if saturation:
        g_v = g["u_max"] * np.tanh(v / g["u_max"])  # eq. (3)
        eta_dot = -eta + M0_inv @ g_v - M0_inv @ v  # eq. (39)
    else:
        eta_dot = -eta
    # eq. (38); sig, not a bare power, where a solver step leaves theta_hat slightly negative.
    theta_hat_dot = (
        g["c2"] * np.sum(z2**2 * PhiPhi) / (2 * g["c1"] ** 2)
        - g["c3"] * theta_hat
        - g["c4"] * sig(theta_hat, g["gamma2"])
    )
    return dict(
        v=v, z1=z1, z2=z2, theta_hat_dot=theta_hat_dot, eta_dot=eta_dot, abar=abar, alpha=alpha, vbar=vbar, rho=rho
    )


def nsftsmc_law(t, x, params=NSFTSMC_PARAMS, saturation=True):
    """NSFTSMC (eq. 58) at (t, x): dict with v = tau, z1 = e, z2 = S. It has no anti-saturation
    state (`saturation` only acts in the plant), so theta_hat and eta stay at 0."""
    p = params
    q, qd = x[:2], x[2:4]
    q_d, qd_d, qdd_d = reference(t)
    e, ed = q - q_d, qd - qd_d
    S = e + sig(e, p["Gamma1"]) + sig(ed, p["Gamma2"])

    M0 = mass_matrix(q, NOMINAL_MASSES)
    M0_inv = inv2(M0)
    F = -M0_inv @ (coriolis(q, qd, NOMINAL_MASSES) @ qd + gravity(q, NOMINAL_MASSES)) - qdd_d
    rho = spectral_norm_sym2(M0_inv) * (p["b0"] + p["b1"] * np.sqrt(q @ q) + p["b2"] * (qd @ qd))
    tau = -M0 @ (
        p["zeta2"] * S
        + (rho + p["zeta1"]) * S / (np.sqrt(S @ S) + p["delta"])
        + F
        + (1 + p["Gamma1"] * np.abs(e) ** (p["Gamma1"] - 1)) * sig(ed, 2 - p["Gamma2"]) / p["Gamma2"]
    )
    return dict(v=tau, z1=e, z2=S, theta_hat_dot=0.0, eta_dot=np.zeros(2))


def computed_torque(q, qd, acc):
    """M0(q) acc + C0(q, qd) qd + G0(q): the nominal inverse dynamics."""
    return mass_matrix(q, NOMINAL_MASSES) @ acc + coriolis(q, qd, NOMINAL_MASSES) @ qd + gravity(q, NOMINAL_MASSES)


def ct_pd_law(t, q, qd, kp, kd):
    """Computed-torque PD: v = M0 (qdd_d - kp e - kd ed) + C0 qd + G0."""
    q_d, qd_d, qdd_d = reference(t)
    return computed_torque(q, qd, qdd_d - kp * (q - q_d) - kd * (qd - qd_d))


def ct_pid_law(t, q, qd, s, kp, kd, ki, kaw, saturation=True):
    """Computed-torque PID with back-calculation: (v, ds/dt), s the integral of e;
    ds/dt = e - (kaw / ki) M0^-1 (sat(v) - v)."""
    q_d, qd_d, qdd_d = reference(t)
    e = q - q_d
    v = computed_torque(q, qd, qdd_d - kp * e - kd * (qd - qd_d) - ki * s)
    if not saturation:
        return v, e
    return v, e - (kaw / ki) * inv2(mass_matrix(q, NOMINAL_MASSES)) @ (sat(v, U_MAX) - v)


def pd_gravity_law(t, q, qd, kp, kd):
    """PD + gravity compensation: v = -kp e - kd ed + G0(q)."""
    q_d, qd_d, _ = reference(t)
    return -kp * (q - q_d) - kd * (qd - qd_d) + gravity(q, NOMINAL_MASSES)


LAWS = {"sfftac": sfftac_law, "nsftsmc": nsftsmc_law}


def closed_loop_rhs(t, x, controller="sfftac", saturation=True, with_disturbance=True):
    """dx/dt of M qdd + C qd + G = sat(v) + d(t) with the true masses, (7,)."""
    out = LAWS[controller](t, x, saturation=saturation)
    q, qd = x[:2], x[2:4]
    u = sat(out["v"], U_MAX) if saturation else out["v"]
    tau = u + (disturbance(t) if with_disturbance else 0.0)
    qdd = inv2(mass_matrix(q, TRUE_MASSES)) @ (tau - coriolis(q, qd, TRUE_MASSES) @ qd - gravity(q, TRUE_MASSES))
    return np.concatenate([qd, qdd, [out["theta_hat_dot"]], out["eta_dot"]])


def signals(t, x, controller="sfftac"):
    """The saved signals of the package's Trajectory at one instant: u, z1, z2, theta_hat, eta."""
    out = LAWS[controller](t, x)
    return dict(u=sat(out["v"], U_MAX), z1=out["z1"], z2=out["z2"], theta_hat=x[4], eta=x[5:7])


def rollout(controller, x0, t1, *, method, rtol, atol, save_dt=0.01):
    """solve_ivp of the paper's closed loop from x0 = [q(0), qd(0)] (theta_hat = eta = 0),
    evaluated (dense output) on the grid 0, save_dt, ..., t1.

    Returns ts (N,), xs (N, 7) and SciPy's result (status, nfev).
    """
    ts = np.arange(int(round(t1 / save_dt)) + 1) * save_dt
    y0 = np.concatenate([np.asarray(x0, dtype=float), np.zeros(3)])
    sol = solve_ivp(
        closed_loop_rhs, (0.0, ts[-1]), y0, method=method, t_eval=ts, rtol=rtol, atol=atol, args=(controller,)
    )
    return ts, sol.y.T, sol


def digital_rollout(controller, x0, t1, rate, eps=None, noise_q=0.0, noise_qd=0.0, delay=0, save_dt=0.01):
    """The sampled controller of docs/digital.md, written from its definition: at t_k = k / rate the law
    reads q + noise_q eps[k, 0] and qd + noise_qd eps[k, 1] (eps (K + 1, 2, 2) standard normals, or
    none), u_k = sat(v_k) is held on [t_k, t_k+1) (from t_k+1 with delay=1), theta_hat and eta advance
    by forward Euler with step 1 / rate, and the true plant is integrated between samples by solve_ivp
    (DOP853, rtol 1e-11). Needs rate to be a multiple of 1 / save_dt.

    Returns ts (N,), q (N, 2) on the save grid, and the torque variation sum_k>=1 |u_k - u_k-1|_1 / t1.
    """
    ts_ = 1.0 / rate
    per_save = int(round(save_dt * rate))
    n_samples = int(round(t1 * rate))
    y = np.asarray(x0, dtype=float).copy()
    ctrl = np.zeros(3)  # theta_hat, eta1, eta2
    u_hold, u_next = np.zeros(2), np.zeros(2)
    tv, qs = 0.0, []

    def plant(t, y, u):
        q, qd = y[:2], y[2:]
        tau = u + disturbance(t)
        qdd = inv2(mass_matrix(q, TRUE_MASSES)) @ (tau - coriolis(q, qd, TRUE_MASSES) @ qd - gravity(q, TRUE_MASSES))
        return np.concatenate([qd, qdd])

    for k in range(n_samples + 1):
        t = k * ts_
        if k % per_save == 0:
            qs.append(y[:2].copy())
        meas = y.copy()
        if eps is not None:
            meas[:2] += noise_q * eps[k, 0]
            meas[2:] += noise_qd * eps[k, 1]
        out = LAWS[controller](t, np.concatenate([meas, ctrl]))
        u_k = sat(out["v"], U_MAX)
        ctrl = ctrl + ts_ * np.concatenate([[out["theta_hat_dot"]], out["eta_dot"]])
        if delay == 0:
            u_apply = u_k
        else:
            u_apply, u_next = u_next, u_k
        if k > 0:
            tv += np.sum(np.abs(u_apply - u_hold))
        u_hold = u_apply
        if k < n_samples:
            sol = solve_ivp(plant, (t, t + ts_), y, method="DOP853", rtol=1e-11, atol=1e-12, args=(u_hold,))
            y = sol.y[:, -1]
    ts = np.arange(len(qs)) * save_dt
    return ts, np.asarray(qs), tv / t1
