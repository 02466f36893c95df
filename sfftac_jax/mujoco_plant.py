"""MuJoCo as the true plant: an arm's MJCF stepped by MJX between the digital controller's samples.

`--plant mujoco` replaces the project's own rigid-body plant (robots/urdf_arm.py) with the arm's MuJoCo
model (written from the same table of links, robots/description.py), which adds what the project's plant
lacks: each joint's armature (rotor inertia), viscous damping, dry friction loss (a constraint, solved by
MuJoCo's solver), joint limits (soft constraints), and MuJoCo's own integrator (implicitfast by default).
The torque u of the digital loop is the motors' `ctrl` (gear 1), the disturbance d(t) a generalised force
(`qfrc_applied`, evaluated at each MuJoCo step's start). The controller and its nominal model are unchanged.

MJX (mujoco.mjx) runs the model in JAX: jit, vmap over initial states and plants, forward-mode derivatives,
float64 once `jax_enable_x64` is set. Between two ticks of the digital loop the plant takes `steps` MuJoCo
steps from (q, qd) with the held torque. The model's constraint solver has no warm start (its MJCF says so),
so (q, qd) is the whole state: MuJoCo's C library stepping the same model with the same torques (`replay`)
gives the same rollout (tests/test_mujoco.py).

A batch of plants (plant spread and payload, sfftac_jax/uncertainty.py) scales each link's mass and inertia
and sets the payload body's mass in the compiled model, row by row. MuJoCo's constraint regularisation
(dof_invweight0, computed when a model is compiled) stays the nominal model's there; `simulate`, which runs
one plant, compiles the exact model it steps and writes it as plant.xml.

Measured on this 2-core machine (Panda, 64 states, 200 steps, limits and friction loss on, MuJoCo's default
line search): XLA's CPU option `--xla_cpu_use_fusion_emitters=false` makes a vmapped MJX rollout 43 us per
state and step instead of 26 ms, and its compile 12 s instead of minutes; the command line sets it for
`--plant mujoco` (`sfftac_jax.devices.prefer_mjx_compiles`). A user of the library sets it in XLA_FLAGS before
JAX starts. The shipped models' line-search cap (robots/description.LS_ITERATIONS) makes it 4.7x faster again.
"""

import dataclasses
import functools
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .plant import AbstractManipulator
from .robots.description import INTEGRATOR, TIMESTEP, generated_by, mjcf

EXTRA = "pip install 'sfftac-jax[mujoco]'"
INTEGRATORS = {"implicitfast": "implicitfast", "euler": "Euler", "rk4": "RK4"}
"""MuJoCo's integrators that MJX runs (it has no `implicit`), as the command line and as MJCF names them."""
MAX_TIMESTEP = TIMESTEP
"""The default timestep is the largest divisor of the digital loop's tick that is at most this [s]."""
RATE = 1000
"""The digital loop's default rate with this plant [Hz]."""


class MuJoCoError(ValueError):
    """A MuJoCo plant that cannot be built (one line, exit code 2 on the command line)."""


def modules():
    """(mujoco, mujoco.mjx), or MuJoCoError naming the extra."""
    try:
        import mujoco
        from mujoco import mjx
    except ImportError as err:
        raise MuJoCoError(f"--plant mujoco needs MuJoCo and MJX ({err.name} is missing): {EXTRA}") from None
    return mujoco, mjx


@dataclasses.dataclass(frozen=True)
class MuJoCoSettings:
    """How the MuJoCo plant is built: its timestep [s] (None: from the digital loop's tick, `timestep_for`), its
    integrator, and which of the joints' effects are on (the sim-to-sim gap switches each off in turn)."""

    timestep: float | None = None
    integrator: str = INTEGRATOR
    armature: bool = True
    damping: bool = True
    frictionloss: bool = True
    limits: bool = True

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise MuJoCoError(f"--mujoco-integrator must be one of {', '.join(INTEGRATORS)}, got {self.integrator!r}")
        if self.timestep is not None and not (math.isfinite(self.timestep) and 0 < self.timestep <= 0.1):
            raise MuJoCoError(f"--mujoco-timestep must be a number of seconds in (0, 0.1], got {self.timestep!r}")

    def effects(self) -> dict:
        return {k: getattr(self, k) for k in ("armature", "damping", "frictionloss", "limits")}


def timestep_for(settings: MuJoCoSettings, tick: float) -> tuple[float, int]:
    """(timestep, MuJoCo steps per tick of the digital loop). The given timestep must divide the tick (the
    period of the sample rate, or the common divisor of it and the 0.01 s save step); by default the largest
    divisor of the tick that is at most MAX_TIMESTEP."""
    if settings.timestep is None:
        steps = max(1, math.ceil(tick / MAX_TIMESTEP - 1e-9))
        return tick / steps, steps
    steps = round(tick / settings.timestep)
    if steps < 1 or abs(steps * settings.timestep - tick) > 1e-9 * tick:
        raise MuJoCoError(
            f"--mujoco-timestep {settings.timestep:g} s does not divide the digital loop's tick of {tick:g} s "
            "(the sample period, or its common divisor with the 0.01 s save step): choose a divisor of it"
        )
    return tick / steps, steps


class _Compiled:
    """One compiled MuJoCo model and its MJX twin (hashable by identity: a static field of `MuJoCoArm`, one
    compiled program per model)."""

    def __init__(self, xml: str, n: int):
        mujoco, mjx = modules()
        try:
            self.mj = mujoco.MjModel.from_xml_string(xml)
        except ValueError as err:  # MuJoCo's compiler errors
            raise MuJoCoError(f"MuJoCo refuses the model: {str(err).strip().splitlines()[0]}") from None
        if self.mj.nv != n or self.mj.nu != n:
            raise MuJoCoError(f"the MuJoCo model has {self.mj.nv} joints and {self.mj.nu} motors, the arm {n}")
        self.xml = xml
        self.mx = mjx.put_model(self.mj)
        self.link_bodies = np.asarray([self.mj.jnt_bodyid[j] for j in range(n)])
        self.payload_body = mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_BODY, "payload")
        self.version = mujoco.__version__


@functools.cache
def _compiled(xml: str, n: int) -> _Compiled:
    return _Compiled(xml, n)


def plant_xml(robot, settings: MuJoCoSettings, timestep: float, link_scale=None, payload: float = 0.0) -> str:
    """The MJCF of the robot's MuJoCo plant under `settings` (robots/description.mjcf), or MuJoCoError if the
    robot has no MuJoCo description."""
    if robot.mujoco_links is None:
        raise MuJoCoError(
            f"--plant mujoco: robot {robot.name!r} has no MuJoCo description (arms with one: panda, ur5e)"
        )
    return mjcf(robot.name, robot.mujoco_links, generated_by(f"sfftac_jax.robots.{robot.name}") + "; --plant mujoco",
                timestep=timestep, integrator=INTEGRATORS[settings.integrator], link_scale=link_scale, payload=payload,
                **settings.effects())


def mujoco_arm(robot, settings: MuJoCoSettings, tick: float, link_scale=None, payload: float = 0.0) -> "MuJoCoArm":
    """The robot's MuJoCo plant for a digital loop whose tick is `tick` [s]: compiled with the given link scales
    and payload (the model written by `plant_xml`), with unit scales and no payload as its own parameters."""
    timestep, steps = timestep_for(settings, tick)
    xml = plant_xml(robot, settings, timestep, link_scale, payload)
    n = robot.n
    return MuJoCoArm(compiled=_compiled(xml, n), steps=steps, settings=settings,
                     link_scale=np.ones(n), payload=np.asarray(0.0))


class MuJoCoArm(AbstractManipulator):
    """The true plant as a MuJoCo model stepped by MJX (see the module docstring). Its array leaves are the
    plant parameters a spread draws: link_scale (n,) times each link's mass and inertia, payload [kg] the
    payload body's mass (added to the compiled model's)."""

    compiled: _Compiled = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    settings: MuJoCoSettings = eqx.field(static=True)
    link_scale: Float[Array, " n"]
    payload: Float[Array, ""]

    parameter_fields: ClassVar[tuple[str, ...]] = ("link_scale", "payload")
    integrates_itself: ClassVar[bool] = True
    """The digital loop advances this plant by `hold`, not by its own RK4 of forward_dynamics."""

    @property
    def n_joints(self) -> int:
        return int(self.compiled.mj.nv)

    @property
    def box_size(self) -> int:
        return int(np.shape(self.link_scale)[-1])

    def scaled(self, factors, payload) -> "MuJoCoArm":
        return eqx.tree_at(lambda p: (p.link_scale, p.payload), self,
                           (self.link_scale * factors, self.payload + payload))

    def scaled_names(self) -> list[str]:
        mj = self.compiled.mj
        return [f"{mj.body(int(b)).name} (mass and inertia)" for b in self.compiled.link_bodies]

    @property
    def timestep(self) -> float:
        return float(self.compiled.mj.opt.timestep)

    def model(self):
        """The MJX model of this plant: the compiled one with its link scales and payload applied."""
        c = self.compiled
        mx = c.mx
        mass = jnp.asarray(mx.body_mass).at[c.link_bodies].multiply(self.link_scale)
        mass = mass.at[c.payload_body].add(self.payload)
        inertia = jnp.asarray(mx.body_inertia).at[c.link_bodies].multiply(self.link_scale[:, None])
        return mx.replace(body_mass=mass, body_inertia=inertia)

    def hold(self, disturbance, t, y, u, h: float):
        """[q, qd] after `steps` MuJoCo steps from y = [q, qd] at time t with ctrl = u held and qfrc_applied =
        d(t) at each step's start (h, the tick, is steps x the timestep)."""
        _, mjx = modules()
        n = self.n_joints
        mx = self.model()
        dt = self.timestep
        data = mjx.make_data(mx).replace(qpos=y[:n], qvel=y[n:], ctrl=u, time=jnp.asarray(t, jnp.float64))

        def step(i, d):
            return mjx.step(mx, d.replace(qfrc_applied=disturbance(t + i * dt)))

        data = jax.lax.fori_loop(0, self.steps, step, data) if self.steps > 1 else step(0, data)
        return jnp.concatenate([data.qpos, data.qvel])

    def describe(self) -> dict:
        """The plant as written into summaries: what anyone needs to replay it in MuJoCo."""
        return {
            "engine": f"MuJoCo {self.compiled.version} (MJX)",
            "timestep_s": self.timestep,
            "integrator": self.settings.integrator,  # the model was written from the settings (`plant_xml`)
            "steps_per_tick": int(self.steps),
            **self.settings.effects(),
        }

    # The continuous loop needs the plant's ODE; MuJoCo's constraints (friction loss, limits) are solved per step.
    def _continuous(self, *_):
        raise MuJoCoError("the MuJoCo plant runs only in the digital loop (--rate HZ)")

    mass_matrix = coriolis = gravity = bias = _continuous


def replay(xml: str, x0, ctrl, qfrc_applied) -> np.ndarray:
    """MuJoCo's C library on the model `xml` from x0 = [q, qd]: for each step s, ctrl[s] and qfrc_applied[s]
    applied, mj_step; the states after each step (S, 2n)."""
    mujoco, _ = modules()
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    n = m.nv
    d.qpos[:], d.qvel[:] = x0[:n], x0[n:]
    out = np.empty((len(ctrl), 2 * n))
    for s in range(len(ctrl)):
        d.ctrl[:] = ctrl[s]
        d.qfrc_applied[:] = qfrc_applied[s]
        mujoco.mj_step(m, d)
        out[s, :n], out[s, n:] = d.qpos, d.qvel
    return out
