"""Robots: the arm, its nominal model, reference, disturbance, torque limits and initial-state ranges.

`get_robot(NAME_OR_URDF)` is what every command's `--robot` reads (docs/robots.md):

- `two-link` (default): the paper's planar arm in closed form (plant.TwoLinkArm), as in every
  two-link result of this project.
- `puma560`: the Unimation PUMA 560 (6 joints) from its published parameters (robots/puma560.py),
  dynamics through adam-robotics from the shipped URDF.
- `panda`, `ur5e`: the Franka Emika Panda (7 joints) and the Universal Robots UR5e (6 joints) from their
  published parameters (robots/panda.py, robots/ur5e.py), dynamics through adam-robotics from the shipped
  URDF, and a MuJoCo model of the same bodies for `--plant mujoco` (sfftac_jax/mujoco_plant.py).
- a path to a `.urdf` file: any fixed-base serial arm of revolute joints, torque limits from each
  joint's `effort`, joint ranges from its limits, no armature.

For an n-joint robot other than the two-link arm the controller's nominal model is the true arm with
every link's inertia scaled by NOMINAL_SCALE (the paper's nominal masses are 0.8 of the true ones).

What differs between robots is said by the Robot record (its fields, set by `make_two_link` and
`urdf_robot`) and by its arms (plant.AbstractManipulator's spread and CasADi methods), so that the commands
and the tuner read facts and never ask which kind of arm they have (tests/test_robots.py greps for that).
"""

import dataclasses
import functools
import importlib
import math
import pathlib

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .. import PAPER_CASES
from ..closed_loop import ClosedLoop
from ..controllers import build_controller
from ..disturbance import JointDisturbance, PaperDisturbance
from ..initial_states import Q_RANGE, QD_RANGE, sample_initial_states
from ..plant import AbstractManipulator, paper_nominal_arm, paper_true_arm
from ..reference import ExponentialReference, PaperReference
from .urdf_arm import RobotDescriptionError, URDFArm, check_physical, load_urdf

DATA = pathlib.Path(__file__).parent / "data"
NAMES = ("two-link", "puma560", "panda", "ur5e")
NOMINAL_SCALE = 0.8


@dataclasses.dataclass(frozen=True, eq=False)
class Robot:
    """Everything a command needs to know about one arm (see the module docstring)."""

    name: str
    true_arm: AbstractManipulator
    nominal_arm: AbstractManipulator
    reference: eqx.Module
    disturbance_terms: eqx.Module  # the full disturbance; closed_loop scales it to 0 when it is off
    u_max: np.ndarray | None  # (n,) [N m]; None: the gains' u_max (the two-link arm's 30 N m)
    q_range: tuple[np.ndarray, np.ndarray]  # (n,) lows and highs of q(0) [rad]
    cases: dict = dataclasses.field(default_factory=dict)  # simulate --case K: x0 = [q(0), qd(0)]
    qd_range: tuple[float, float] = QD_RANGE
    source: str = ""
    _: dataclasses.KW_ONLY
    # The facts on which the commands and the tuner differ between robots, each set by its maker.
    sample_q_range: tuple
    """(low, high) of q(0) in the Monte-Carlo default distribution, as sample_initial_states takes them: the
    two-link arm's the scalars (-pi, pi) (its draws and summaries stay those of every earlier run), an arm from a
    description its (n,) joint ranges q_range."""
    state_distribution: str
    """The default distribution of (q(0), qd(0)) in words (the tuner's report)."""
    cases_name: str
    """The simulate cases in words (the bound's summary when it runs them)."""
    true_arm_name: str
    """The true arm's name in the bound's summary."""
    optimality_gap: bool
    """The tuner's optimality gap applies (tuning/gap.py reads bound files of the two-link arm, and ships those of
    its default held-out sets): --bound is refused, and no default bound file is read, for a robot without."""
    vmapped_rollouts: bool
    """Continuous-loop rollouts cost less per state vmapped several at a time than one at a time: an arm from a
    description's vector field is library code of many small ops (5x per state one at a time against 8 vmapped,
    benchmarks/robots.py); the two-link arm's closed form is not, and its adaptive steps would make each lane
    wait for the slowest (the tuner's held-out sets)."""
    stiff_controllers: tuple[str, ...] = ()
    """Controllers whose Monte-Carlo on this arm `montecarlo --solver auto` (the default) runs with the STIFF tier
    (Rodas5P): those for which it reproduced ACCURATE's statistics (benchmarks.validate_tier) and ran faster;
    every other controller, and every other arm, keeps ACCURATE."""
    mujoco_links: tuple | None = None
    """The arm's table of links (robots/description.Link) from which its MuJoCo model is written for
    `--plant mujoco`; None: the arm has no MuJoCo description."""

    @property
    def n(self) -> int:
        return int(np.shape(self.q_range[0])[0])

    def closed_loop(
        self, controller: str = "sfftac", gains=None, *, disturbance: bool = True, saturation: bool = True,
    ) -> ClosedLoop:
        """The robot under any registered controller (sfftac_jax.controllers), with `gains` its parameters
        (default: its defaults); another controller's parameters lend it only their u_max. Every
        controller gets the robot's actuator limit (the two-link arm: that of the gains, 30 N m by default)."""
        u_max = None if self.u_max is None else jnp.asarray(self.u_max)  # the robot's own limit, if it has one
        ctrl = build_controller(controller, self.nominal_arm, gains, u_max=u_max)
        return ClosedLoop(
            plant=self.true_arm,
            controller=ctrl,
            reference=self.reference,
            disturbance=eqx.tree_at(lambda d: d.scale, self.disturbance_terms, 1.0 if disturbance else 0.0),
            saturation=saturation,
            n=self.n,
        )

    def with_true_arm(self, arm: AbstractManipulator) -> "Robot":
        """The same robot around another true plant (`--plant mujoco`: its MuJoCo plant); the controller's nominal
        model, reference and disturbance are unchanged."""
        return dataclasses.replace(self, true_arm=arm)

    def case_states(self) -> np.ndarray:
        """The simulate cases in order of their number, as rows [q, qd] (two-link: the paper's cases 1, 2)."""
        return np.asarray([self.cases[c] for c in sorted(self.cases)], dtype=np.float64)

    def sample_states(self, key, n: int) -> np.ndarray:
        """n rows [q, qd] of the Monte-Carlo default distribution: q(0) uniform in sample_q_range (q_range),
        qd(0) in qd_range."""
        return np.asarray(sample_initial_states(key, n, self.n, self.sample_q_range, self.qd_range))

    def describe(self) -> dict:
        """The robot as written into every summary."""
        return {
            "name": self.name,
            "n_joints": self.n,
            "u_max": None if self.u_max is None else [float(x) for x in self.u_max],
            "q0_range": [[float(a), float(b)] for a, b in zip(*self.q_range, strict=True)],
            "qd0_range": [float(x) for x in self.qd_range],
            "source": self.source,
        }


def make_two_link() -> Robot:
    return Robot(
        name="two-link",
        true_arm=paper_true_arm(),
        nominal_arm=paper_nominal_arm(),
        reference=PaperReference(),
        disturbance_terms=PaperDisturbance(),
        u_max=None,
        q_range=(np.full(2, Q_RANGE[0]), np.full(2, Q_RANGE[1])),
        cases={k: tuple(v) for k, v in PAPER_CASES.items()},
        source="the paper's Section IV, closed form (eq. 55-57)",
        sample_q_range=Q_RANGE,  # scalars, so that the two-link draws stay those of every earlier run
        state_distribution="q(0) uniform in [-pi, pi]^2, qd(0) uniform in [-1, 1]^2",
        cases_name="paper cases",
        true_arm_name="paper_true_arm",
        optimality_gap=True,
        vmapped_rollouts=False,
        # SFFTAC's boundary layer is stiff: Rodas5P 4.4x Tsit5 at equal statistics; NSFTSMC is not (0.66x).
        stiff_controllers=("sfftac",),
    )


def paper_like_disturbance(u_max: np.ndarray) -> JointDisturbance:
    """The paper's disturbance per joint, scaled by u_max_i / 30 N m: joint i takes the paper's
    0.5 sin(200 pi t) plus its slow term 2 sin t (odd i) or cos 2t (even i)."""
    n = len(u_max)
    odd = np.arange(n) % 2 == 0  # joints 1, 3, 5 (0-based 0, 2, 4)
    s = np.asarray(u_max, np.float64) / 30.0
    return JointDisturbance(
        hf=0.5 * s,
        lf=np.where(odd, 2.0, 1.0) * s,
        omega=np.where(odd, 1.0, 2.0),
        phase=np.where(odd, 0.0, math.pi / 2),
    )


def urdf_robot(
    name: str, path: pathlib.Path, *, gravity=(0.0, 0.0, -9.81), armature=None, u_max=None, q_start=None,
    q_final=None, source: str = "", check_links: bool = True, mujoco_links: tuple | None = None,
) -> Robot:
    """A robot from a URDF: limits and ranges from the description unless given. Unless check_links is False,
    a link that no rigid body can be (`urdf_arm.check_physical`) is refused."""
    model = load_urdf(str(path), tuple(float(g) for g in gravity))
    if check_links:
        check_physical(model, path.name)
    n = model.n
    if u_max is None:
        u_max = model.effort
        bad = [j for j, e in zip(model.joint_names, u_max, strict=True) if not (np.isfinite(e) and e > 0)]
        if bad:
            raise RobotDescriptionError(
                f"{path.name}: joint(s) {bad} need a positive <limit effort=...> (the torque limit)"
            )
    u_max = np.asarray(u_max, np.float64)
    lower, upper = np.maximum(model.lower, -math.pi), np.minimum(model.upper, math.pi)
    if np.any(lower >= upper):
        raise RobotDescriptionError(f"{path.name}: a joint's lower limit is not below its upper limit")
    mid = 0.5 * (lower + upper)
    q_start = mid - 0.25 * (upper - lower) if q_start is None else np.asarray(q_start, np.float64)
    q_final = mid + 0.25 * (upper - lower) if q_final is None else np.asarray(q_final, np.float64)
    armature = np.zeros(n) if armature is None else np.asarray(armature, np.float64)
    # simulate's cases: at rest, 0.5 rad off the reference's start on every joint, alternating in sign
    # (case 1 +, -, +, ...; case 2 the opposite), kept inside the joint ranges.
    offset = 0.5 * (-1.0) ** np.arange(n)
    cases = {k: tuple(float(v) for v in np.concatenate([np.clip(q_start + sign * offset, lower, upper), np.zeros(n)]))
             for k, sign in ((1, 1.0), (2, -1.0))}
    true_arm = URDFArm(model=model, link_scale=np.ones(n), payload=np.asarray(0.0), armature=armature)
    nominal = eqx.tree_at(lambda a: a.link_scale, true_arm, np.full(n, NOMINAL_SCALE))
    return Robot(
        name=name,
        true_arm=true_arm,
        nominal_arm=nominal,
        reference=ExponentialReference(q_start=q_start, q_final=q_final),
        disturbance_terms=paper_like_disturbance(u_max),
        u_max=u_max,
        q_range=(lower, upper),
        cases=cases,
        source=source or str(path),
        sample_q_range=(lower, upper),
        state_distribution=f"q(0) uniform in each joint's range, qd(0) uniform in [-1, 1]^{n} (robot {name})",
        cases_name=f"{name} cases",
        true_arm_name=name,
        optimality_gap=False,
        vmapped_rollouts=True,
        mujoco_links=mujoco_links,
    )


def make_puma560() -> Robot:
    from . import puma560 as spec

    return urdf_robot(
        "puma560",
        DATA / "puma560.urdf",
        gravity=spec.GRAVITY,
        armature=spec.ARMATURE,
        u_max=spec.U_MAX,
        q_start=spec.Q_START,
        q_final=spec.Q_FINAL,
        source="Corke & Armstrong-Helouvry (ICRA 1994) via Robotics Toolbox's Puma560 (sfftac_jax/robots/puma560.py)",
        # The published link 1 is mass 0 with one moment, about joint 1's axis: the only part of a link turning
        # about a fixed axis that enters the dynamics. Not a rigid body, but exact for this arm, so not refused.
        check_links=False,
    )


def make_described(module) -> Robot:
    """An arm whose description module (robots/panda.py, robots/ur5e.py) holds its table of links: the project's
    plant and nominal model from the shipped URDF, `--plant mujoco` from the MJCF written from the same table."""
    name = module.__name__.rsplit(".", 1)[-1]
    # The armature (rotor inertia) is a number of the arm's description, as the PUMA's: the project's plant and
    # the controller's model have it (exact, as the paper's J1, J2), the MuJoCo plant adds damping, friction loss
    # and limits. Without it the Panda's wrist would be 0.005 kg m^2 about joint 7, on which the paper's
    # disturbance (0.8 N m there) is 160 rad/s^2 of acceleration (docs/mujoco.md).
    return urdf_robot(
        name, DATA / f"{name}.urdf", armature=[link.armature for link in module.LINKS], q_start=module.Q_START,
        q_final=module.Q_FINAL, source=module.SOURCE, mujoco_links=module.LINKS,
    )


@functools.cache
def get_robot(name: str) -> Robot:
    """The robot called `name` (one of NAMES) or described by the URDF file at `name` (cached: one Robot,
    and so one compiled program, per name in a process).

    Raises RobotDescriptionError with a one-line message for an unknown name or a bad description."""
    if name == "two-link":
        return make_two_link()
    if name == "puma560":
        return make_puma560()
    if name in ("panda", "ur5e"):
        return make_described(importlib.import_module(f".{name}", __name__))
    path = pathlib.Path(name)
    if path.suffix.lower() == ".urdf":
        if not path.is_file():
            raise RobotDescriptionError(f"--robot {name}: no such file")
        return urdf_robot(path.stem, path)
    raise RobotDescriptionError(f"unknown robot {name!r}: choose one of {', '.join(NAMES)} or a path to a .urdf file")


__all__ = ["NAMES", "Robot", "RobotDescriptionError", "URDFArm", "get_robot"]
