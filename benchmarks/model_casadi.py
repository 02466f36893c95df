"""The paper's SFFTAC closed loop in CasADi, integrated by SUNDIALS CVODES: the strongest peer a user would pick.

An independent implementation of `sfftac_jax.closed_loop.ClosedLoop.vector_field` for the paper's
loop (disturbance and saturation on), written as one CasADi SX expression of (t, x, P) with P from
`model_numpy.loop_parameters`; `tests/test_benchmarks_smoke.py` checks that it equals the project's
vector field at random states. CVODES gets the exact Jacobian from CasADi's algorithmic
differentiation of that expression, and `Function.map(n, "thread", k)` runs n rollouts over k threads.
"""

import casadi as ca
import numpy as np

N_STATE = 7
N_PARAM = 33


def _sig(x, p):
    """sig^p(x) = |x|^p sgn(x), 0 at x = 0 (as sfftac_jax.sig)."""
    return ca.if_else(x == 0, 0, ca.sign(x) * ca.exp(p * ca.log(ca.fabs(x) + (x == 0))))


def _arm_terms(arm, q, qd):
    l1, l2, m1, m2, J1, J2, g = (arm[i] for i in range(7))
    c2, s2 = ca.cos(q[1]), ca.sin(q[1])
    m12 = m2 * l2**2 + m2 * l1 * l2 * c2
    m11 = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2 + J1
    m22 = m2 * l2**2 + J2
    h = m2 * l1 * l2 * s2
    cqd = ca.vertcat(-h * qd[1] * qd[0] - h * (qd[0] + qd[1]) * qd[1], h * qd[0] * qd[0])
    g2 = m2 * l2 * g * ca.cos(q[0] + q[1])
    G = ca.vertcat((m1 + m2) * l1 * g * ca.cos(q[0]) + g2, g2)
    return (m11, m12, m22), cqd, G


def _solve2(M, b):
    m11, m12, m22 = M
    det = m11 * m22 - m12 * m12
    return ca.vertcat(m22 * b[0] - m12 * b[1], m11 * b[1] - m12 * b[0]) / det


def vector_field_sx(t, x, P):
    """dx/dt (7,) as an SX expression of the scalar t, the state x (7,) and the parameters P (33,)."""
    k1, k2, k3, l1, l2, l3, g1, g2, c1, c2, c3, c4, w1, w2, s1, s2, s3, s4, umax = (P[i] for i in range(19))
    true_arm, nominal_arm = P[19:26], P[26:33]
    q, qd, th, eta = x[0:2], x[2:4], x[4], x[5:7]

    e1, e4 = ca.exp(-t), ca.exp(-4 * t)
    q_d = ca.vertcat(1.25 - 1.4 * e1 + 0.35 * e4, 1.25 + e1 - 0.25 * e4)
    qd_d = ca.vertcat(1.4 * e1 - 1.4 * e4, -e1 + e4)
    qdd_d = ca.vertcat(-1.4 * e1 + 5.6 * e4, e1 - 4 * e4)

    z1 = q - q_d
    abar = ca.vertcat(*[k1 * z1[i] + k2 * _sig(z1[i], g1) + k3 * _sig(z1[i], g2) for i in range(2)])
    alpha = -(abar**2) * z1 / ca.sqrt(z1**2 * abar**2 + w1**2)
    z2 = qd - alpha - qd_d - eta

    M0, C0qd, G0 = _arm_terms(nominal_arm, q, qd)
    F = _solve2(M0, -C0qd - G0) - qdd_d
    Z = ca.vertcat(q, qd)
    Phi = s1 / (s2 + ca.exp(-Z / s3)) + s4
    PhiPhi = ca.sumsqr(Phi)
    vbar = ca.vertcat(*[l1 * z2[i] + l2 * _sig(z2[i], g1) + l3 * _sig(z2[i], g2) for i in range(2)])
    vbar = vbar + F + th * PhiPhi * z2 / (2 * c1**2) + eta
    rho = vbar**2 * z2 / ca.sqrt(z2**2 * vbar**2 + w2**2)
    m11, m12, m22 = M0
    v = -ca.vertcat(m11 * rho[0] + m12 * rho[1], m12 * rho[0] + m22 * rho[1])
    eta_dot = -eta + _solve2(M0, umax * ca.tanh(v / umax) - v)
    th_dot = c2 * ca.sumsqr(z2) * PhiPhi / (2 * c1**2) - c3 * th - c4 * _sig(th, g2)

    u = ca.fmin(ca.fmax(v, -umax), umax)
    d = 0.5 * ca.sin(200 * np.pi * t) + ca.vertcat(2 * ca.sin(t), ca.cos(2 * t))
    M, Cqd, G = _arm_terms(true_arm, q, qd)
    qdd = _solve2(M, u + d - Cqd - G)
    return ca.vertcat(qd, qdd, th_dot, eta_dot)


def vector_field_function() -> ca.Function:
    """f(t, x, P) -> dx/dt as a CasADi Function (for the test against the project)."""
    t, x, P = ca.SX.sym("t"), ca.SX.sym("x", N_STATE), ca.SX.sym("P", N_PARAM)
    return ca.Function("f", [t, x, P], [vector_field_sx(t, x, P)])


def cvodes_integrator(t1: float, method: str = "bdf", iteration: str = "newton", rtol: float = 1e-7,
                      atol: float | None = None, max_num_steps: int = 2_000_000, sensitivities: bool = False):
    """A CasADi `integrator` from 0 to t1 with CVODES: method 'bdf' or 'adams', iteration 'newton' or
    'functional'. Inputs x0 (7,) and p (33,); output xf (7,). Solver statistics: `Function.stats()`."""
    t, x, P = ca.SX.sym("t"), ca.SX.sym("x", N_STATE), ca.SX.sym("P", N_PARAM)
    dae = {"t": t, "x": x, "p": P, "ode": vector_field_sx(t, x, P)}
    opts = {
        "abstol": rtol if atol is None else atol,
        "reltol": rtol,
        "max_num_steps": max_num_steps,
        "linear_multistep_method": method,
        "nonlinear_solver_iteration": iteration,
    }
    if sensitivities:
        opts["fsens_err_con"] = True  # the sensitivities take part in the error test, as the states do
    return ca.integrator("cvodes", "cvodes", dae, 0.0, t1, opts)


def cvodes_final_states(x0s: np.ndarray, P: np.ndarray, t1: float, threads: int = 2, **kwargs) -> np.ndarray:
    """Final states (B, 7) of the rollouts from x0s (B, 4) (theta_hat(0) = eta(0) = 0), `map`ped over threads."""
    F = cvodes_integrator(t1, **kwargs)
    B = x0s.shape[0]
    X0 = np.hstack([x0s, np.zeros((B, 3))]).T
    mapped = F.map(B, "thread", threads)
    out = mapped(x0=X0, p=np.repeat(P[:, None], B, axis=1))
    return np.asarray(out["xf"]).T


def cvodes_stats(x0s: np.ndarray, P: np.ndarray, t1: float, **kwargs) -> dict:
    """Mean steps, RHS calls and linear-solver setups per rollout of CVODES over the rows of x0s (B, 4), one
    at a time (CasADi keeps the statistics of the last call of an unmapped integrator)."""
    F = cvodes_integrator(t1, **kwargs)
    keys = {"nsteps": "steps_per_rollout", "nfevals": "rhs_per_rollout", "nlinsetups": "linear_setups_per_rollout"}
    sums = dict.fromkeys(keys.values(), 0.0)
    for x0 in np.asarray(x0s, dtype=np.float64):
        F(x0=np.concatenate([x0, np.zeros(3)]), p=P)
        st = F.stats()
        for k, name in keys.items():
            sums[name] += float(st[k])
    return {name: v / len(x0s) for name, v in sums.items()}


def ise_value_and_gradient(x0s: np.ndarray, P: np.ndarray, t1: float, tuned: list[int], save_dt: float = 0.01,
                           threads: int = 2, method: str = "bdf", rtol: float = 1e-8):
    """A function g -> (mean ISE, d mean ISE / d g) over the rollouts from x0s (B, 4), with g the entries
    `tuned` of P. ISE is the project's: the trapezoidal rule of ||q - q_d||^2 on the grid 0, save_dt, ..., t1.
    The gradient is CasADi's forward derivative of the CVODES integrator in len(tuned) directions, i.e.
    CVODES integrates the forward sensitivity equations alongside the states."""
    n = int(round(t1 / save_dt))
    grid = np.arange(n + 1) * save_dt
    t, x, p = ca.SX.sym("t"), ca.SX.sym("x", N_STATE), ca.SX.sym("P", N_PARAM)
    dae = {"t": t, "x": x, "p": p, "ode": vector_field_sx(t, x, p)}
    opts = {"abstol": rtol, "reltol": rtol, "max_num_steps": 2_000_000, "linear_multistep_method": method,
            "nonlinear_solver_iteration": "newton", "fsens_err_con": True}
    F = ca.integrator("cvodes_grid", "cvodes", dae, 0.0, grid[1:], opts)
    B = x0s.shape[0]
    g = ca.MX.sym("g", len(tuned))
    entries = [ca.MX(float(v)) for v in P]
    for k, i in enumerate(tuned):
        entries[i] = g[k]
    Pg = ca.vertcat(*entries)
    X0 = np.hstack([x0s, np.zeros((B, 3))]).T
    xf = F.map(B, "thread", threads)(x0=X0, p=ca.repmat(Pg, 1, B))["xf"]  # (7, B n), rollout by rollout
    e1, e4 = np.exp(-grid[1:]), np.exp(-4 * grid[1:])
    q_d = np.tile(np.stack([1.25 - 1.4 * e1 + 0.35 * e4, 1.25 + e1 - 0.25 * e4]), (1, B))
    sq = ca.sum1((xf[0:2, :] - q_d) ** 2)  # (1, B n)
    w = np.full(n, save_dt)
    w[-1] = 0.5 * save_dt
    z1_0 = x0s[:, :2] - np.array([1.25 - 1.4 + 0.35, 1.25 + 1.0 - 0.25])
    ise0 = 0.5 * save_dt * np.sum(z1_0**2)  # the t = 0 ends of the trapezoids, fixed by x0
    J = (ca.mtimes(sq, np.tile(w, B)) + ise0) / B
    value = ca.Function("ise", [g], [J])
    fwd = value.forward(len(tuned))

    def value_and_gradient(g0):
        J0 = value(g0)
        return float(J0), np.asarray(fwd(g0, J0, np.eye(len(tuned)))).ravel()

    return value_and_gradient
