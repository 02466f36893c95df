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


def _trig(q):
    """cos q1, cos q2, sin q2, cos(q1 + q2): what the arm's terms need of q."""
    return ca.cos(q[0]), ca.cos(q[1]), ca.sin(q[1]), ca.cos(q[0] + q[1])


def _arm_terms(arm, trig, qd):
    l1, l2, m1, m2, J1, J2, g = (arm[i] for i in range(7))
    c1, c2, s2, c12 = trig
    m12 = m2 * l2**2 + m2 * l1 * l2 * c2
    m11 = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2 + J1
    m22 = m2 * l2**2 + J2
    h = m2 * l1 * l2 * s2
    cqd = ca.vertcat(-h * qd[1] * qd[0] - h * (qd[0] + qd[1]) * qd[1], h * qd[0] * qd[0])
    g2 = m2 * l2 * g * c12
    G = ca.vertcat((m1 + m2) * l1 * g * c1 + g2, g2)
    return (m11, m12, m22), cqd, G


def _solve2(M, b):
    m11, m12, m22 = M
    det = m11 * m22 - m12 * m12
    return ca.vertcat(m22 * b[0] - m12 * b[1], m11 * b[1] - m12 * b[0]) / det


def control_sx(t, q, qd, th, eta, P, trig=None):
    """SFFTAC's law at (t, q, qd, theta_hat, eta): (u (2,) saturated, theta_hat', eta' (2,)) as SX expressions;
    `trig` of q (default: computed here; the continuous loop shares the plant's)."""
    k1, k2, k3, l1, l2, l3, g1, g2, c1, c2, c3, c4, w1, w2, s1, s2, s3, s4, umax = (P[i] for i in range(19))
    nominal_arm = P[26:33]

    e1, e4 = ca.exp(-t), ca.exp(-4 * t)
    q_d = ca.vertcat(1.25 - 1.4 * e1 + 0.35 * e4, 1.25 + e1 - 0.25 * e4)
    qd_d = ca.vertcat(1.4 * e1 - 1.4 * e4, -e1 + e4)
    qdd_d = ca.vertcat(-1.4 * e1 + 5.6 * e4, e1 - 4 * e4)

    z1 = q - q_d
    abar = ca.vertcat(*[k1 * z1[i] + k2 * _sig(z1[i], g1) + k3 * _sig(z1[i], g2) for i in range(2)])
    alpha = -(abar**2) * z1 / ca.sqrt(z1**2 * abar**2 + w1**2)
    z2 = qd - alpha - qd_d - eta

    M0, C0qd, G0 = _arm_terms(nominal_arm, _trig(q) if trig is None else trig, qd)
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
    return ca.fmin(ca.fmax(v, -umax), umax), th_dot, eta_dot


def plant_sx(t, q, qd, u, P, trig=None):
    """qdd (2,) of the true arm under the torque u plus the disturbance d(t), as an SX expression."""
    d = 0.5 * ca.sin(200 * np.pi * t) + ca.vertcat(2 * ca.sin(t), ca.cos(2 * t))
    M, Cqd, G = _arm_terms(P[19:26], _trig(q) if trig is None else trig, qd)
    return _solve2(M, u + d - Cqd - G)


def vector_field_sx(t, x, P):
    """dx/dt (7,) as an SX expression of the scalar t, the state x (7,) and the parameters P (33,)."""
    q, qd, th, eta = x[0:2], x[2:4], x[4], x[5:7]
    trig = _trig(q)
    u, th_dot, eta_dot = control_sx(t, q, qd, th, eta, P, trig)
    return ca.vertcat(qd, plant_sx(t, q, qd, u, P, trig), th_dot, eta_dot)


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


def digital_sample_function(rate: int, substeps: int, noise_q: float, noise_qd: float) -> ca.Function:
    """One sample of the digital loop of docs/digital.md (no delay, measured velocity, forward Euler adaptive
    states): (x (7,), t, eps (4,) = the standard normal draws for q then qd, P) -> (x one sample later, u held),
    the plant by `substeps` classical RK4 steps with u held."""
    ts = 1.0 / rate
    dt = ts / substeps
    x, t, e, P = ca.SX.sym("x", N_STATE), ca.SX.sym("t"), ca.SX.sym("eps", 4), ca.SX.sym("P", N_PARAM)
    u, th_dot, eta_dot = control_sx(t, x[0:2] + noise_q * e[0:2], x[2:4] + noise_qd * e[2:4], x[4], x[5:7], P)

    def f(s, y):
        return ca.vertcat(y[2:4], plant_sx(s, y[0:2], y[2:4], u, P))

    y = x[0:4]
    for i in range(substeps):
        s = t + i * dt
        k1 = f(s, y)
        k2 = f(s + 0.5 * dt, y + 0.5 * dt * k1)
        k3 = f(s + 0.5 * dt, y + 0.5 * dt * k2)
        k4 = f(s + dt, y + dt * k3)
        y = y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function("sample", [x, t, e, P], [ca.vertcat(y, x[4:7] + ts * ca.vertcat(th_dot, eta_dot)), u])


def digital_block_function(sample: ca.Function, rate: int, samples: int) -> ca.Function:
    """`samples` calls of `sample` (a `digital_sample_function` at `rate`) inlined into one SX function, with the
    torque variation carried: (x (7,), u_prev (2,), tv, t, eps (4, samples), P) -> (x, u_prev, tv) `samples`
    samples later."""
    x, u_prev, tv, t = ca.SX.sym("x", N_STATE), ca.SX.sym("u_prev", 2), ca.SX.sym("tv"), ca.SX.sym("t")
    e, P = ca.SX.sym("eps", 4, samples), ca.SX.sym("P", N_PARAM)
    y, up, acc = x, u_prev, tv
    for j in range(samples):
        y, u = sample(y, t + j / rate, e[:, j], P)
        acc = acc + ca.sum1(ca.fabs(u - up))
        up = u
    return ca.Function("block", [x, u_prev, tv, t, e, P], [y, up, acc])


def digital_program(rate: int, substeps: int, per_save: int, n_samples: int, noise_q: float, noise_qd: float,
                    n_rows: int, threads: int = 2, jit: bool = False):
    """run(x0s (B, 4), eps (B, K + 1, 2, 2), P) -> (q on the save grid (B, N, 2), torque variation sums (B,)) of
    the digital rollouts with the draws eps, K = n_samples = (N - 1) per_save, B = n_rows: one save interval's
    `per_save` samples as one SX function (`digital_block_function`), `mapaccum` over the N - 1 intervals,
    `map`ped over the rows on `threads` threads; then the last sample's torque. Building it is the compile:
    with jit, the block function is compiled to C by CasADi's `jit` (gcc -O3 -march=native, needs a compiler)."""
    B, n_blocks = n_rows, n_samples // per_save
    one = digital_sample_function(rate, substeps, noise_q, noise_qd)
    block = digital_block_function(one, rate, per_save)
    if jit:
        opts = {"jit": True, "compiler": "shell", "jit_options": {"flags": ["-O3", "-march=native"]}}
        block = ca.Function("block_c", block.sx_in(), block.call(block.sx_in()), opts)
    sample = one.map(B, "thread", threads)
    rollout = block.mapaccum("rollout", n_blocks, 3).map(B, "thread", threads)  # x, u_prev and tv accumulate

    def run(x0s, eps, P):
        E = eps.reshape(B, n_samples + 1, 4)
        X0 = np.hstack([x0s, np.zeros((B, 3))]).T
        P_B = np.repeat(P[:, None], B, axis=1)
        u0 = np.asarray(sample(X0, 0.0, E[:, 0].T, P_B)[1])  # (2, B): u_0 opens the sum
        T = np.tile(np.arange(n_blocks) * per_save / rate, B)[None, :]
        blocks = E[:, :n_samples].reshape(B, n_blocks, per_save, 4)
        E_b = np.transpose(blocks, (3, 0, 1, 2)).reshape(4, B * n_blocks * per_save)
        xs, us, tvs = rollout(X0, u0, np.zeros((1, B)), T, E_b, P_B)
        xs = np.asarray(xs).reshape(N_STATE, B, n_blocks)
        us = np.asarray(us).reshape(2, B, n_blocks)
        # The last sample (t_K) counts only through its torque: the torque variation's final |u_K - u_K-1|.
        u_last = np.asarray(sample(xs[:, :, -1], n_samples / rate, E[:, -1].T, P_B)[1])
        tv = np.asarray(tvs).reshape(B, n_blocks)[:, -1] + np.sum(np.abs(u_last - us[:, :, -1]), axis=0)
        q = np.empty((B, n_blocks + 1, 2))
        q[:, 0] = x0s[:, :2]
        q[:, 1:] = np.transpose(xs[0:2], (1, 2, 0))
        return q, tv

    return run
