"""One arm's published parameters, written as the two descriptions the project runs: a URDF and an MJCF.

An arm is a table of `Link`s (robots/panda.py, robots/ur5e.py). From it `urdf` writes the URDF whose
rigid-body terms (adam's CRBA and RNEA, robots/urdf_arm.py) are the project's own plant and the
controller's nominal model, and `mjcf` writes the MuJoCo model of the same bodies that `--plant mujoco`
steps (sfftac_jax/mujoco_plant.py), with what only a physics engine's model carries: each joint's
armature, damping, friction loss and limits, and torque motors. Both come from one table, so that they
describe the same bodies (tests/test_mujoco.py: M(q) and C qd + G equal to 1e-10).

Frames follow MuJoCo's convention: link i's frame sits at `pos` in link i-1's frame, turned by the unit
quaternion `quat` (w, x, y, z), and joint i turns link i about `axis` in its own frame. The MJCF adds one
jointless body, `payload`, at the origin of the last link's frame: the plant's payload (a point mass,
sfftac_jax/uncertainty.py) is that body's mass, 0 in the shipped file.
"""

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class Link:
    """One moving link and the joint that turns it (SI units; inertia about the centre of mass in the link frame,
    as MuJoCo's fullinertia: Ixx, Iyy, Izz, Ixy, Ixz, Iyz)."""

    name: str
    joint: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    axis: tuple[float, float, float]
    range: tuple[float, float]  # joint limits [rad]
    effort: float  # torque limit [N m]
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]
    armature: float  # reflected rotor inertia [kg m^2] (MuJoCo only)
    damping: float  # viscous joint damping [N m s / rad] (MuJoCo only)
    frictionloss: float  # dry joint friction [N m] (MuJoCo only)


def unit_quaternion(quat) -> np.ndarray:
    q = np.asarray(quat, np.float64)
    return q / np.linalg.norm(q)


def rotation(quat) -> np.ndarray:
    """The rotation matrix of a quaternion (w, x, y, z), normalised first (as MuJoCo reads one)."""
    w, x, y, z = unit_quaternion(quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF's roll, pitch, yaw of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return (math.atan2(R[2, 1], R[2, 2]), math.atan2(-R[2, 0], math.hypot(R[2, 1], R[2, 2])),
            math.atan2(R[1, 0], R[0, 0]))


def inertia_about_com(mass: float, diag, quat) -> tuple[float, ...]:
    """MuJoCo's (mass, diaginertia, inertial quat) as a full inertia in the body frame (Ixx, Iyy, Izz, Ixy, Ixz,
    Iyz): R diag(I) R^T."""
    R = rotation(quat)
    full = R @ np.diag(np.asarray(diag, np.float64)) @ R.T
    return (full[0, 0], full[1, 1], full[2, 2], full[0, 1], full[0, 2], full[1, 2])


def _f(values) -> str:
    return " ".join(repr(float(v)) for v in values)


def urdf(name: str, links: tuple[Link, ...], header: str) -> str:
    """The URDF text: a massless root link `base`, then each link with its joint (revolute, limits and effort)."""
    out = ['<?xml version="1.0"?>', f"<!-- {header} -->", f'<robot name="{name}">', '  <link name="base"/>']
    parent = "base"
    for link in links:
        ixx, iyy, izz, ixy, ixz, iyz = (repr(float(v)) for v in link.inertia)
        out += [
            f'  <joint name="{link.joint}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="{link.name}"/>',
            f'    <origin xyz="{_f(link.pos)}" rpy="{_f(rpy(rotation(link.quat)))}"/>',
            f'    <axis xyz="{_f(link.axis)}"/>',
            f'    <limit lower="{float(link.range[0])!r}" upper="{float(link.range[1])!r}" '
            f'effort="{float(link.effort)!r}" velocity="10"/>',
            "  </joint>",
            f'  <link name="{link.name}">',
            "    <inertial>",
            f'      <origin xyz="{_f(link.com)}" rpy="0 0 0"/>',
            f'      <mass value="{float(link.mass)!r}"/>',
            f'      <inertia ixx="{ixx}" ixy="{ixy}" ixz="{ixz}" iyy="{iyy}" iyz="{iyz}" izz="{izz}"/>',
            "    </inertial>",
            "  </link>",
        ]
        parent = link.name
    out.append("</robot>")
    return "\n".join(out) + "\n"


TIMESTEP = 0.001
"""The shipped MJCF's timestep [s]; `--plant mujoco` sets its own (a divisor of the digital loop's tick)."""
LS_ITERATIONS = 8
"""The constraint solver's line-search iterations (MuJoCo's default 50). Along a 10 s closed loop of the Panda the
accelerations equal the default's to 2e-14 with 8 (0.85 rad/s^2 apart with 4; MuJoCo's C library); MJX, which runs
a vmapped batch's line search for as long as its slowest lane, steps 4.7x faster (21 against 97 us per state and
step, friction loss and limits on; tests/test_mujoco.py checks the accelerations)."""
INTEGRATOR = "implicitfast"
"""MuJoCo's integrator in the shipped MJCF: semi-implicit in the joint damping (MJX has no `implicit`)."""


def mjcf(name: str, links: tuple[Link, ...], header: str, *, timestep: float = TIMESTEP,
         integrator: str = INTEGRATOR, link_scale=None, payload: float = 0.0, armature: bool = True,
         damping: bool = True, frictionloss: bool = True, limits: bool = True) -> str:
    """The MJCF text: nested bodies with explicit inertials (no geometry: the arm's dynamics only), joints with
    armature, damping, friction loss and limits, the `payload` body, and one torque motor per joint (gear 1,
    ctrlrange the torque limit), in joint order, so that data.ctrl = u applies the torque u.

    The keywords give one plant of `--plant mujoco`: link i's mass and inertia times link_scale[i], a point
    mass `payload` [kg], and each of the joints' effects switched off with False. Numbers are written with
    every digit (repr), so that the file is the model exactly."""
    scale = np.ones(len(links)) if link_scale is None else np.asarray(link_scale, np.float64)
    out = [f"<!-- {header} -->", f'<mujoco model="{name}">', '  <compiler angle="radian" autolimits="true"/>',
           f'  <option timestep="{float(timestep)!r}" integrator="{integrator}" ls_iterations="{LS_ITERATIONS}">',
           # No warm start of the constraint solver: the state is (q, qd) alone, so that a rollout restarted
           # from a saved state, or replayed from its torques, is the same rollout.
           '    <flag warmstart="disable"/>', "  </option>", "  <worldbody>"]
    indent = "    "
    for link, s in zip(links, scale, strict=True):
        joint = (f'name="{link.joint}" axis="{_f(link.axis)}" range="{_f(link.range)}" '
                 f'limited="{"true" if limits else "false"}" armature="{float(link.armature) if armature else 0.0!r}" '
                 f'damping="{float(link.damping) if damping else 0.0!r}" '
                 f'frictionloss="{float(link.frictionloss) if frictionloss else 0.0!r}"')
        inertia = [float(s) * float(v) for v in link.inertia]
        out += [
            f'{indent}<body name="{link.name}" pos="{_f(link.pos)}" quat="{_f(unit_quaternion(link.quat))}">',
            f'{indent}  <inertial mass="{float(s) * float(link.mass)!r}" pos="{_f(link.com)}" '
            f'fullinertia="{_f(inertia)}"/>',
            f"{indent}  <joint {joint}/>",
        ]
        indent += "  "
    out += [f'{indent}<body name="payload" pos="0 0 0">',
            f'{indent}  <inertial mass="{float(payload)!r}" pos="0 0 0" diaginertia="0 0 0"/>',
            f"{indent}</body>"]
    for _ in links:
        indent = indent[:-2]
        out.append(f"{indent}</body>")
    out += ["  </worldbody>", "  <actuator>"]
    for link in links:
        u = float(link.effort)
        out.append(f'    <motor name="{link.joint}" joint="{link.joint}" gear="1" ctrlrange="{-u!r} {u!r}"/>')
    out += ["  </actuator>", "</mujoco>"]
    return "\n".join(out) + "\n"


def generated_by(module_name: str) -> str:
    return f"generated by python -m {module_name}; see that module for the source of every number"


def write(module_name: str, name: str, links: tuple[Link, ...], folder) -> None:
    """Write FOLDER/NAME.urdf and FOLDER/NAME.xml (each arm module's `python -m`)."""
    import pathlib

    header = generated_by(module_name)
    folder = pathlib.Path(folder)
    (folder / f"{name}.urdf").write_text(urdf(name, links, header))
    (folder / f"{name}.xml").write_text(mjcf(name, links, header))
