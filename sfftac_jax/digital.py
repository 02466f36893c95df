"""The digital controller: sampled, noisy measurements, a zero-order hold, discrete adaptive states.

The definition (docs/digital.md), for a sample period Ts = 1 / rate:

- at t_k = k Ts the controller reads the measured state: q_m = q + n_q (Gaussian, std `noise_q`,
  independent per joint and sample), rounded to the encoder resolution `quantization` if set; and
  qd_m = qd + n_qd (`velocity="measured"`), or a first-order low-pass (cutoff `cutoff` Hz) of the
  finite difference (q_m,k - q_m,k-1) / Ts (`velocity="diff"`; the filter starts at qd(0));
- it evaluates its law with its current adaptive states (SFFTAC: theta_hat, eta) and holds
  u_k = sat(v_k) on [t_k, t_k+1), or one sample later with `delay=1` (u = 0 before the first);
- it advances its adaptive states by forward Euler with step Ts (`adaptive="euler"`), or, with
  `adaptive="exact"`, integrates their linear decay exactly over the sample (eta' = -eta + b holds
  eta -> e^-Ts eta + (1 - e^-Ts) b), which stays stable for any Ts;
- between samples the true plant integrates M qdd + C qd + G = u_k + d(t) with classical RK4 on
  substeps of at most `max_substep` (the plant alone is not stiff: the stiff boundary layer of rho
  lives in the controller, which is frozen between samples; docs/digital.md has the measurement).

Everything is a `lax.scan` over a fixed grid, so a rollout costs the same for every initial state,
vmaps in lockstep without waste, and is forward- and reverse-mode differentiable. The noise is drawn
once per rollout from its key (common random numbers: the same key gives the same noise for every
gain, so gradients and comparisons see the same sensor).

The scan's tick is h = 1 / lcm(rate, 1 / save_dt) (rates are whole numbers of Hz), so that both the
sample instants and the saved grid (every 0.01 s) fall on ticks.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .batch import trajectory_metrics
from .closed_loop import ClosedLoop, traced_once
from .jacobian_jvp import through_jacobian
from .metrics import TOL
from .simulate import SAVE_DT, Trajectory, as_traced, save_grid

VELOCITY_MODES = ("measured", "diff")
ADAPTIVE_UPDATES = ("euler", "exact")
MAX_RATE = 100_000
"""Highest sample rate [Hz]: a 10 s rollout at 100 kHz is 1e6 controller evaluations."""
MAX_SUBSTEP = 5e-4
"""Longest RK4 step of the plant between samples [s]. Measured on the two-link arm (50 random states and held
torques, one 1 ms interval, against 100 RK4 substeps): local error 5e-9 rad with one 1 ms step, 3e-10 with two
(this setting), 2e-11 with four. Over a 10 s rollout at 1 kHz the paper cases' ISE agreed to 1e-5 relative
with 1e-5 s substeps; the trajectories themselves differ by up to 1e-3 rad whatever the substep, because the
sampled loop amplifies round-off in its boundary layer (docs/digital.md)."""


class DigitalError(ValueError):
    """An inadmissible digital-loop setting (one line, exit code 2 on the command line)."""


class DigitalLoop(eqx.Module):
    """How the controller is sampled (see the module docstring). Every field is static: one compile per setting."""

    rate: int = eqx.field(static=True)
    delay: int = eqx.field(static=True, default=0)
    noise_q: float = eqx.field(static=True, default=0.0)
    noise_qd: float = eqx.field(static=True, default=0.0)
    quantization: float = eqx.field(static=True, default=0.0)
    velocity: str = eqx.field(static=True, default="measured")
    cutoff: float = eqx.field(static=True, default=0.0)
    adaptive: str = eqx.field(static=True, default="euler")
    max_substep: float = eqx.field(static=True, default=MAX_SUBSTEP)

    def __check_init__(self):
        rate = self.rate
        if isinstance(rate, bool) or not isinstance(rate, (int, np.integer)) or not 1 <= rate <= MAX_RATE:
            raise DigitalError(f"--rate must be a whole number of Hz in [1, {MAX_RATE}], got {rate!r}")
        if self.delay not in (0, 1):
            raise DigitalError(f"--delay must be 0 or 1 samples, got {self.delay!r}")
        for flag, value in (("--noise-q", self.noise_q), ("--noise-qd", self.noise_qd),
                            ("--quantization", self.quantization)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and 0.0 <= value <= 1.0):
                raise DigitalError(f"{flag} must be a finite number in [0, 1], got {value!r}")
        if self.velocity not in VELOCITY_MODES:
            raise DigitalError(f"--velocity must be 'measured' or 'diff:CUTOFF_HZ', got {self.velocity!r}")
        if self.velocity == "diff" and not (math.isfinite(self.cutoff) and 0.0 < self.cutoff <= MAX_RATE):
            raise DigitalError(f"--velocity diff:CUTOFF_HZ needs a cutoff in (0, {MAX_RATE}] Hz, got {self.cutoff!r}")
        if self.adaptive not in ADAPTIVE_UPDATES:
            raise DigitalError(f"--adaptive-update must be one of {', '.join(ADAPTIVE_UPDATES)}, got {self.adaptive!r}")
        if not (math.isfinite(self.max_substep) and self.max_substep > 0):
            raise DigitalError(f"max_substep must be a finite number > 0, got {self.max_substep!r}")

    @property
    def ts(self) -> float:
        """The sample period [s]."""
        return 1.0 / self.rate

    @property
    def noisy(self) -> bool:
        return self.noise_q > 0 or self.noise_qd > 0

    def describe(self) -> dict:
        """The setting as written into every summary."""
        return {
            "rate_hz": int(self.rate),
            "delay_samples": int(self.delay),
            "noise_q_rad": float(self.noise_q),
            "noise_qd_rad_per_s": float(self.noise_qd),
            "quantization_rad": float(self.quantization),
            "velocity": "measured" if self.velocity == "measured" else f"diff:{self.cutoff:g}",
            "adaptive_update": self.adaptive,
            "plant_solver": f"RK4, substeps <= {self.max_substep:g} s",
        }

    @property
    def tick(self) -> float:
        """The scan's tick h [s] on the default save grid (the module docstring): Ts / ticks per sample."""
        return self.ts / self.grid(1.0)[0]

    def grid(self, t1: float, save_dt: float = SAVE_DT) -> tuple[int, int, int]:
        """(ticks per sample, ticks per save step, saved points N) for horizon t1."""
        saves_per_s = round(1.0 / save_dt)
        if abs(saves_per_s * save_dt - 1.0) > 1e-12:
            raise DigitalError(f"the save step {save_dt} must divide 1 s")
        ticks_per_s = math.lcm(int(self.rate), saves_per_s)
        n = len(save_grid(t1, save_dt))
        return ticks_per_s // int(self.rate), ticks_per_s // saves_per_s, n


def parse_velocity(text: str) -> tuple[str, float]:
    """'measured' -> ('measured', 0); 'diff:50' -> ('diff', 50.0); DigitalError otherwise."""
    if text == "measured":
        return "measured", 0.0
    head, sep, tail = str(text).partition(":")
    if head == "diff" and sep:
        try:
            cutoff = float(tail)
        except ValueError:
            cutoff = math.nan
        if math.isfinite(cutoff) and cutoff > 0:
            return "diff", cutoff
    raise DigitalError(f"--velocity {text!r}: expected 'measured' or 'diff:CUTOFF_HZ' with a cutoff > 0, e.g. diff:50")


def sensor_noise(digital: DigitalLoop, key: jax.Array, n_samples: int, n: int) -> jax.Array:
    """The standard normal draws of one rollout, (n_samples, 2, n): [k, 0] for q, [k, 1] for qd at sample k."""
    return jax.random.normal(key, (n_samples, 2, n), jnp.float64)


def _plant_rhs(plant, disturbance, t, y, u):
    n = y.shape[0] // 2
    q, qd = y[:n], y[n:]
    return jnp.concatenate([qd, plant.forward_dynamics_scalar(q, qd, u + disturbance(t))])


def _control(loop: ClosedLoop, t, q, qd, s):
    """The controller's output from the measured (q, qd) and its states s at time t, and the torque sat(v)."""
    out = loop.controller(t, q, qd, s, loop.reference(t), loop.saturation)
    return out, loop.actuator(out.v)


# For an arm with closed-form dynamics (the two-link arm), the plant and the law are jitted, as ClosedLoop.evaluate,
# so that a program traces them once per input shape: a rollout calls the plant at 4 sites (the RK4 stages; 8
# before the loop was rotated, below) and the law at 2. The digital tuner step's compile fell from
# 7.2-9.3 to 5.1-6.3 s (forward) and from 19.1-21.1 to 9.6-17.7 s (value and gradient), the same cost, run times
# no slower (`python -m benchmarks.tuner_step --robot two-link`, two pairs). An arm whose dynamics are a CasADi
# graph has that graph jitted already (robots/casadi_jax.py), and on the PUMA 560 these jits made the tuner's
# digital gradient run 4.3 s per iteration of the fair table's command against 3.0 s (one run each), so such an
# arm keeps the plain functions.
_plant_rhs_jit = eqx.filter_jit(_plant_rhs)
_control_jit = eqx.filter_jit(_control)


_RK4_C = (0.0, 0.5, 0.5, 1.0)
_RK4_B = (1.0 / 6.0, 2.0 / 6.0, 2.0 / 6.0, 1.0 / 6.0)


def _rk4(plant, disturbance, t, y, u, h: float, substeps: int):
    """The plant with the torque u held over [t, t + h], in `substeps` classical RK4 steps.

    An arm with closed-form dynamics (`AbstractManipulator.closed_form`, the two-link arm) has its four stages
    written out, which XLA fuses best. Any other arm's stages run as a loop over the tableau, so that the
    program holds one copy of its dynamics instead of four: on the PUMA 560 (a URDF's CRBA and RNEA, ~3 000
    scalar operations per evaluation) that cut the compile of the tuner's 1 kHz gradient from 202 to 120 s, and
    it ran 5 % faster (`python -m benchmarks.tuner_step`); on the two-link arm the loop made the gradient 25 %
    slower (a probe, 2026-12-18).
    """
    dt = h / substeps
    rhs = traced_once(plant, _plant_rhs, _plant_rhs_jit)

    def step(i, y):
        s = t + i * dt
        k1 = rhs(plant, disturbance, s, y, u)
        k2 = rhs(plant, disturbance, s + 0.5 * dt, y + 0.5 * dt * k1, u)
        k3 = rhs(plant, disturbance, s + 0.5 * dt, y + 0.5 * dt * k2, u)
        k4 = rhs(plant, disturbance, s + dt, y + dt * k3, u)
        return y + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def rolled_step(i, y):
        s = t + i * dt

        def stage(carry, cb):  # stage i: k_i = f(s + c_i dt, y + c_i dt k_(i-1)) (c_i = a_(i, i-1) for RK4)
            k_prev, acc = carry
            c, b = cb
            k = rhs(plant, disturbance, s + c * dt, y + c * dt * k_prev, u)
            return (k, acc + b * k), None

        zeros = jnp.zeros_like(y)
        (_, acc), _ = jax.lax.scan(stage, (zeros, zeros), (jnp.array(_RK4_C), jnp.array(_RK4_B)))
        return y + dt * acc

    if not plant.closed_form:
        step = rolled_step
    return jax.lax.fori_loop(0, substeps, step, y) if substeps > 1 else step(0, y)


def _advance(plant, disturbance, t, y, u, h: float, substeps: int):
    """The plant with u held over [t, t + h]: a plant that integrates itself (the MuJoCo plant,
    sfftac_jax/mujoco_plant.py) by its own steps, any other by `_rk4` on its forward dynamics."""
    if plant.integrates_itself:
        return plant.hold(disturbance, t, y, u, h)
    return _rk4(plant, disturbance, t, y, u, h, substeps)


def plant_tick(loop: ClosedLoop, t, y, u, h: float, substeps: int, jacobian: bool = False):
    """The true plant of `loop` over one tick of length h (`_advance`); with `jacobian`, its forward-mode
    tangents go through the tick's Jacobian in (y, u) (`jacobian_jvp`): the same values, cheaper with more than
    3n tangents (one per tuned gain)."""
    if not jacobian:
        return _advance(loop.plant, loop.disturbance, t, y, u, h, substeps)
    return through_jacobian(lambda p, y, u: _advance(p[0], p[1], p[2], y, u, h, substeps),
                            (loop.plant, loop.disturbance, t), y, u)


def simulate_digital(
    loop: ClosedLoop, x0, t1: float = 10.0, digital: DigitalLoop | None = None, key=None, *, save_dt: float = SAVE_DT,
    plant_jacobian: bool = False, held_torques: bool = False,
) -> tuple[Trajectory, jax.Array]:
    """(trajectory on the saved grid, torque variation per second) of `loop` under `digital` from x0 = [q, qd].

    The saved u is the torque held at each grid time, v and z2 those of the latest sample. The torque
    variation is sum over joints and samples k >= 1 of |u_k - u_(k-1)| / t1 [N m / s], u_k the torque
    applied from t_k. key: the sensor-noise key (default PRNGKey(0)). plant_jacobian: forward-mode tangents
    through the plant go through each tick's Jacobian (`plant_tick`; the same values, for gradients with
    respect to more parameters than 3n). Never raises on a diverging rollout: check `Trajectory.success`.
    held_torques: also return the torque applied over each tick, (ticks, n), as a third value (what a replay of
    the rollout in another simulator applies: `mujoco_plant.replay`).
    """
    if digital is None:
        raise DigitalError("simulate_digital needs a DigitalLoop")
    a, b, n_save = digital.grid(t1, save_dt)
    key = jax.random.PRNGKey(0) if key is None else key
    traj, tv, held = _simulate_digital(as_traced(loop), jnp.asarray(x0, jnp.float64), key, digital, a, b, n_save,
                                       float(t1), bool(plant_jacobian), bool(held_torques))
    return (traj, tv, held.reshape(-1, loop.n)) if held_torques else (traj, tv)


@eqx.filter_jit
def _simulate_digital(loop: ClosedLoop, x0, key, digital: DigitalLoop, a: int, b: int, n_save: int, t1: float,
                      plant_jacobian: bool = False, held_torques: bool = False):
    n = loop.n
    ts = digital.ts
    h = ts / a
    substeps = max(1, math.ceil(h / digital.max_substep - 1e-9))
    n_samples = (n_save - 1) * b // a + 1
    eps = sensor_noise(digital, key, n_samples, n) if digital.noisy else None
    beta = 1.0 - math.exp(-2.0 * math.pi * digital.cutoff * ts) if digital.velocity == "diff" else 0.0
    zeros = jnp.zeros(n, jnp.float64)
    controller = loop.controller
    control = traced_once(loop.plant, _control, _control_jit)

    carry0 = dict(
        y=x0, s=jnp.zeros(controller.state_size(n), jnp.float64), u=zeros, u_next=zeros, v=zeros, z2=zeros,
        q_prev=x0[:n], qd_filt=x0[n:], tv=jnp.zeros((), jnp.float64),
    )

    def sample(c, k, t):
        """The controller's work at sample k (time t): measure, evaluate, hold, advance its states."""
        q, qd = c["y"][:n], c["y"][n:]
        q_m, qd_m = q, qd
        if eps is not None:
            q_m = q + digital.noise_q * eps[k, 0]
            qd_m = qd + digital.noise_qd * eps[k, 1]
        if digital.quantization > 0:
            q_m = digital.quantization * jnp.round(q_m / digital.quantization)
        qd_filt = c["qd_filt"]
        if digital.velocity == "diff":
            raw = (q_m - c["q_prev"]) / ts
            qd_filt = jnp.where(k > 0, qd_filt + beta * (raw - qd_filt), qd_filt)
            qd_m = qd_filt
        out, u_k = control(loop, t, q_m, qd_m, c["s"])
        s = controller.sampled_update(c["s"], out.state_dot, ts, exact=digital.adaptive == "exact")
        u_apply, u_next = (u_k, c["u_next"]) if digital.delay == 0 else (c["u_next"], u_k)
        tv = c["tv"] + jnp.where(k > 0, jnp.sum(jnp.abs(u_apply - c["u"])), 0.0)
        return dict(c, s=s, u=u_apply, u_next=u_next, v=out.v, z2=out.z2,
                    q_prev=q_m, qd_filt=qd_filt, tv=tv)

    def tick(c, m):
        """Tick m (time m h): the controller's sample, if one falls on it."""
        t = m * h
        if a == 1:
            c = sample(c, m, t)
        else:
            on = m % a == 0
            c = jax.tree.map(lambda x, y: jnp.where(on, x, y), sample(c, m // a, t), c)
        return c

    def record(c, t):
        q, qd = c["y"][:n], c["y"][n:]
        q_ref = loop.reference(t)[0]
        theta_hat, eta = controller.adaptive_signals(c["s"], n)
        return dict(q=q, qd=qd, q_ref=q_ref, u=c["u"], v=c["v"], z1=q - q_ref, z2=c["z2"], eta=eta,
                    theta_hat=theta_hat)

    def advance(c, m):
        return dict(c, y=plant_tick(loop, m * h, c["y"], c["u"], h, substeps, plant_jacobian))

    # The ticks run in the order tick(0), record(0), then per save interval advance(m), tick(m + 1) for its b
    # ticks and record at its end: the sequence of a loop that records at the start of each interval, rotated so
    # that the scan body holds the one copy of the plant step and of the law (two laws in all, with tick(0)).
    # The unrotated loop held each interval's first tick apart: two copies of the plant and three of the law. On
    # the PUMA 560 the rotation cut the tuner gradient's compile from 100-103 s to 42-43 s (`python -m
    # benchmarks.tuner_step`, two pairs). The same operations in the same order: one rollout is
    # the same bit for bit; a vmapped batch agrees to round-off (~1e-13 relative), XLA fusing the new body its way.
    def step(c, m):
        return tick(advance(c, m), m + 1), (c["u"] if held_torques else None)

    def save_interval(c, j):
        m0 = j * b
        c, held = jax.lax.scan(step, c, m0 + jnp.arange(b))
        return c, (record(c, (m0 + b) * h), held)

    c = tick(carry0, 0)
    first = record(c, 0.0)
    c, (recs, held) = jax.lax.scan(save_interval, c, jnp.arange(n_save - 1))
    ys = jax.tree.map(lambda f, r: jnp.concatenate([f[None], r]), first, recs)
    t = jnp.arange(n_save) * (b * h)
    row_finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v.reshape(n_save, -1)), axis=1) for v in ys.values()]), 0)
    traj = Trajectory(
        t=t, **ys, success=jnp.all(row_finite) & jnp.isfinite(c["tv"]),
        t_reached=jnp.max(jnp.where(jnp.cumprod(row_finite).astype(bool), t, -jnp.inf)),
        num_steps=jnp.asarray(n_samples),
    )
    return traj, c["tv"] / t1, held


def digital_rollout_metrics(
    loop: ClosedLoop, x0, t1: float, digital: DigitalLoop, key, tol: float = TOL
) -> dict[str, jax.Array]:
    """`batch.rollout_metrics` of one digital rollout, plus torque_variation () [N m / s]."""
    traj, tv = simulate_digital(loop, x0, t1, digital, key)
    metrics = trajectory_metrics(traj, tol)
    # A rollout that failed (non-finite) never settles.
    metrics["settle_time"] = jnp.where(traj.success, metrics["settle_time"], jnp.inf)
    return {**metrics, "torque_variation": tv}


def row_key(noise_seed: int, row) -> jax.Array:
    """The noise key of row `row` of a batch: fold_in(PRNGKey(noise_seed), row) (row may be traced)."""
    return jax.random.fold_in(jax.random.PRNGKey(noise_seed), jnp.asarray(row).astype(jnp.uint32))
