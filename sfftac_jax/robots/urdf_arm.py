"""A fixed-base serial arm whose M(q) and C(q, qd) qd + G(q) come from its URDF through adam-robotics.

adam (github.com/ami-iit/adam) implements the composite-rigid-body algorithm (M) and the recursive
Newton-Euler algorithm (C qd + G) on a parsed URDF, with the same code for several array backends.
adam models a floating base; a fixed base is its joint-space block with the base at the identity
and at rest. The simulation runs adam's algorithms once through its CasADi backend, on symbols for
q, qd and the plant parameters, and evaluates the resulting scalar expressions in JAX
(`casadi_jax.sx_function`: jit-, vmap- and autodiff-able, float64; on a CPU 15x (M) and 33x
(C qd + G) faster than adam's JAX backend, benchmarks/RESULTS.md section 7). adam's JAX backend on
the same URDF is kept as the independent check (`RigidBodyModel.adam_mass_matrix`, `adam_bias`;
tests/test_robots.py).

Plant uncertainty enters as per-link factors: link k's whole spatial inertia (mass, first moment and
rotational inertia, i.e. mass and inertia scaled together with the centre of mass kept) is multiplied
by `link_scale[k]`, and a point `payload` [kg] sits at the origin of the last link's frame. M and
C qd + G are linear in each link's spatial inertia, so these are the parameters a nominal model gets
wrong. They are array leaves: a batch of plants is one URDFArm with a leading axis on them.

`armature` (n,) adds diag(armature) to M: the reflected rotor inertia J_m G^2 of a geared joint,
which a URDF cannot express (the paper's J1, J2 enter the same way).
"""

import contextlib
import functools
import pathlib
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..plant import AbstractManipulator


class RobotDescriptionError(ValueError):
    """A robot description that cannot be read or does not describe a fixed-base serial arm."""


MAX_JOINTS = 12
"""The most actuated joints of a URDF arm. The dynamics are built as one symbolic expression whose size grows
quickly with the joints, and XLA compiles it whole: `simulate --t1 0.01 --solver fast` of a 9-joint chain took
27 s and 0.9 GB on a 2-core machine, of a 12-joint chain 56 s and 2.2 GB, and of a 40-joint chain it had not
finished in 300 s at 19 GB."""

MAX_DESCRIPTION_BYTES = 16 * 2**20
"""The largest URDF read (published arm descriptions are tens of kilobytes; meshes are separate files)."""


class RigidBodyModel:
    """A parsed URDF: adam's algorithms, the actuated joints in order and each moving link's inertia.

    Hashable by identity, so that it can be a static field of an equinox module; `load_urdf` caches
    one per (path, gravity) so that every arm built from one file shares one compiled program.
    """

    def __init__(self, path: pathlib.Path, gravity: tuple[float, float, float]):
        try:
            import adam.casadi
            import adam.jax
            from urdf_parser_py import urdf as urdf_parser

            from .casadi_jax import sx_function
        except ImportError as err:  # adam-robotics, casadi and liecasadi are the `arms` extra
            raise RobotDescriptionError(
                f"robot descriptions need adam-robotics with its CasADi backend ({err.name} is missing): "
                "pip install 'sfftac-jax[arms]'"
            ) from None
        self.path = pathlib.Path(path)
        from ..io import InputError, read_input

        try:
            # Bytes, not text: lxml refuses a str that carries an encoding declaration
            # (<?xml version="1.0" encoding="UTF-8"?>, as most published URDFs begin), and decodes bytes itself.
            # A regular file of at most MAX_DESCRIPTION_BYTES (sfftac_jax.io): not a FIFO, not /dev/zero.
            text = read_input(self.path, "robot description", MAX_DESCRIPTION_BYTES)
        except InputError as err:
            raise RobotDescriptionError(str(err)) from None
        try:
            robot = urdf_parser.URDF.from_xml_string(text)
        except Exception as err:  # urdf_parser_py raises bare Exceptions and lxml errors
            raise RobotDescriptionError(f"{self.path.name}: not a valid URDF ({_first_line(err)})") from None
        joints = [j for j in robot.joints if j.type in ("revolute", "continuous")]
        others = [j.name for j in robot.joints if j.type not in ("revolute", "continuous", "fixed")]
        if others:
            raise RobotDescriptionError(f"{self.path.name}: only revolute joints are supported, got {others}")
        if not joints:
            raise RobotDescriptionError(f"{self.path.name}: no revolute joint")
        mimics = [j.name for j in joints if getattr(j, "mimic", None) is not None]
        if mimics:
            # A mimic joint follows another one's angle: simulating it as an actuated joint of its own, as adam
            # would, is another robot, silently.
            raise RobotDescriptionError(f"{self.path.name}: <mimic> joints are not supported (joint(s) "
                                        f"{', '.join(mimics)} follow another joint); give each joint its own actuator")
        if len(joints) > MAX_JOINTS:
            raise RobotDescriptionError(f"{self.path.name}: {len(joints)} actuated joints, more than the "
                                        f"{MAX_JOINTS} supported (the dynamics of a longer chain take too long to "
                                        "compile)")
        if len({j.parent for j in joints}) != len(joints):
            raise RobotDescriptionError(f"{self.path.name}: a branching tree, not a serial arm")
        self.joint_names = _serial_order(joints, self.path.name)
        by_name = {j.name: j for j in joints}
        self.n = len(self.joint_names)
        self.effort = np.array([_effort(by_name[j]) for j in self.joint_names], np.float64)
        self.lower = np.array([_limit(by_name[j], "lower") for j in self.joint_names])
        self.upper = np.array([_limit(by_name[j], "upper") for j in self.joint_names])
        # The URDF spec lets <origin> and <axis> default (identity, x axis); adam needs them written out.
        for j in robot.joints:
            j.origin = j.origin if j.origin is not None else urdf_parser.Pose(xyz=[0.0, 0.0, 0.0], rpy=[0.0, 0.0, 0.0])
            j.axis = j.axis if j.axis is not None else [1.0, 0.0, 0.0]
        for link in robot.links:
            if link.inertial is not None and link.inertial.origin is None:
                link.inertial.origin = urdf_parser.Pose(xyz=[0.0, 0.0, 0.0], rpy=[0.0, 0.0, 0.0])
        self._text = robot.to_xml_string()
        try:
            self.kindyn = adam.jax.KinDynComputations(
                self._text, self.joint_names, gravity=np.array([*gravity, 0.0, 0.0, 0.0])
            )
            self._casadi = adam.casadi.KinDynComputations(
                self._text, self.joint_names, gravity=np.asarray(self.kindyn.g)
            )
        except Exception as err:
            raise RobotDescriptionError(f"{self.path.name}: adam cannot build the model ({_first_line(err)})") from None
        algos = self.kindyn.rbdalgos
        # adam pins arrays to the device of a reference array it makes at construction; jax 0.10 refuses
        # that placement for traced values (under jit/vmap), so let jax place them as it does any array.
        algos.math.factory._device = None
        # The moving links, in joint order: node of joint i's child link.
        self._nodes = [algos._joint_index_to_node[i] for i in range(self.n)]
        self._inertia_type = type(algos._spatial_inertias[self._nodes[0]])  # adam's array wrapper
        self.link_names = [by_name[j].child for j in self.joint_names]
        links = {link.name: link for link in robot.links}
        # Each moving link's mass [kg] and rotational inertia about its centre of mass [kg m^2], as written.
        self.link_mass_inertia = [_mass_inertia(links.get(name)) for name in self.link_names]
        self.link_inertias = np.stack([np.asarray(algos._spatial_inertias[k].array) for k in self._nodes])
        if not np.all(np.isfinite(self.link_inertias)):
            raise RobotDescriptionError(f"{self.path.name}: a link inertia is not finite")
        self._symbols = self._symbolic_dynamics()
        q, qd, link_scale, payload, M, b = self._symbols
        self._mass_matrix = sx_function([q, link_scale, payload], M)
        self._bias = sx_function([q, qd, link_scale, payload], b)

    def _symbolic_dynamics(self) -> tuple:
        """(q, qd, link_scale, payload, M, C qd + G): the symbols and adam's CRBA and RNEA of them through
        its CasADi backend, M without armature (see the module docstring)."""
        import casadi as ca  # the `arms` extra, checked in __init__

        q, qd = ca.SX.sym("q", self.n), ca.SX.sym("qd", self.n)
        link_scale, payload = ca.SX.sym("link_scale", self.n), ca.SX.sym("payload")
        kd = self._casadi
        cls = type(kd.rbdalgos._spatial_inertias[self._nodes[0]])
        with self._swapped(kd.rbdalgos, self.scaled_inertias(link_scale, payload, const=ca.DM), cls):
            M = kd.mass_matrix(ca.SX.eye(4), q)[6:, 6:]
            b = kd.bias_force(ca.SX.eye(4), q, ca.SX.zeros(6), qd)[6:]
        return q, qd, link_scale, payload, M, b

    def scaled_inertias(self, link_scale, payload, const=np.asarray) -> list:
        """The moving links' 6x6 spatial inertias of the plant (link_scale, payload), in joint order:
        link i's times link_scale[i], plus a point mass `payload` at the last link's frame origin. Works
        on jnp (traced), NumPy and CasADi values alike (`const` wraps the constant matrices)."""
        point = np.zeros((6, 6))
        point[:3, :3] = np.eye(3)  # a point mass at the frame origin, per kg
        out = [link_scale[i] * const(self.link_inertias[i]) for i in range(self.n)]
        out[-1] = out[-1] + payload * const(point)
        return out

    @contextlib.contextmanager
    def _swapped(self, algos, inertias, wrap):
        """adam reads each link's 6x6 spatial inertia from a list it builds once; for the duration of one
        (traced) call, put the plant's there. Checked by tests/test_robots.py against the closed-form
        two-link arm with the scaled masses and the payload."""
        saved = list(algos._spatial_inertias)
        try:
            for k, inertia in zip(self._nodes, inertias, strict=True):
                algos._spatial_inertias[k] = wrap(inertia)
            yield
        finally:
            algos._spatial_inertias[:] = saved

    @contextlib.contextmanager
    def _inertias(self, link_scale, payload):
        """adam's JAX model with the plant's inertias in place (see `_swapped`)."""
        inertias = self.scaled_inertias(link_scale, payload)
        with self._swapped(self.kindyn.rbdalgos, inertias, lambda a: self._inertia_type(jnp.asarray(a))):
            yield self.kindyn

    def mass_matrix(self, q, link_scale, payload):
        """M(q) of the links (without armature), from the CasADi expressions evaluated in JAX."""
        return self._mass_matrix(q, link_scale, payload)

    def bias(self, q, qd, link_scale, payload):
        """C(q, qd) qd + G(q), from the CasADi expressions evaluated in JAX."""
        return self._bias(q, qd, link_scale, payload)

    def adam_mass_matrix(self, q, link_scale, payload):
        """M(q) of the links by adam's JAX backend: the check on `mass_matrix`."""
        with self._inertias(link_scale, payload) as kd:
            return kd.mass_matrix(jnp.eye(4), q)[6:, 6:]

    def adam_bias(self, q, qd, link_scale, payload):
        """C(q, qd) qd + G(q) by adam's JAX backend: the check on `bias`."""
        with self._inertias(link_scale, payload) as kd:
            return kd.bias_force(jnp.eye(4), q, jnp.zeros(6), qd)[6:]

    def casadi_functions(self, link_scale, payload, armature):
        """(M, bias) as casadi Functions of q and (q, qd), for numeric link scales, payload and armature:
        the simulator's expressions with the plant's numbers in (the optimal-control bound's model)."""
        import casadi as ca

        q, qd, s, p, M_sym, b_sym = self._symbols
        symbols, values = ca.vertcat(s, p), ca.DM([*np.asarray(link_scale, np.float64), float(payload)])
        M = ca.substitute(M_sym, symbols, values) + ca.diag(ca.DM(np.asarray(armature, np.float64)))
        b = ca.substitute(b_sym, symbols, values)
        return ca.Function("M", [q], [M]), ca.Function("bias", [q, qd], [b])

    def link_frames(self, q):
        """(n, 4, 4) world transforms of the moving links' frames."""
        return jnp.stack([self.kindyn.forward_kinematics(name, jnp.eye(4), q) for name in self.link_names])


def _first_line(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__


def _mass_inertia(link) -> tuple[float, np.ndarray]:
    """A URDF link's mass and 3x3 inertia matrix; 0 where it has no <inertial>, <mass> or <inertia>."""
    inertial = None if link is None else link.inertial
    if inertial is None:
        return 0.0, np.zeros((3, 3))
    mass = 0.0 if inertial.mass is None else float(inertial.mass)
    i = inertial.inertia
    if i is None:
        return mass, np.zeros((3, 3))
    return mass, np.array([[i.ixx, i.ixy, i.ixz], [i.ixy, i.iyy, i.iyz], [i.ixz, i.iyz, i.izz]], np.float64)


INERTIA_RTOL = 1e-3
"""Slack of `check_physical`'s inertia tests, relative to the largest principal moment: published URDFs print
moments to 3-4 digits, so that a thin rod or a flat plate (on the boundary Ixx + Iyy = Izz) may miss it by that."""


def check_physical(model: "RigidBodyModel", name: str) -> None:
    """RobotDescriptionError naming the first moving link that no rigid body can be: a mass <= 0, a rotational
    inertia that is not positive semi-definite, or principal moments that break the triangle inequality (the two
    smaller must add up to at least the largest). Zero moments are allowed (a point mass, a thin rod)."""
    for link, (mass, inertia) in zip(model.link_names, model.link_mass_inertia, strict=True):
        if not (np.isfinite(mass) and mass > 0):
            raise RobotDescriptionError(
                f"{name}: link {link!r} has mass {mass:g} kg; every moving link needs a mass > 0"
            )
        if not np.all(np.isfinite(inertia)):
            raise RobotDescriptionError(f"{name}: link {link!r} has a non-finite inertia")
        moments = np.linalg.eigvalsh(inertia)  # ascending
        slack = INERTIA_RTOL * np.max(np.abs(moments))
        shown = ", ".join(f"{m:.4g}" for m in moments)
        if moments[0] < -slack:
            raise RobotDescriptionError(
                f"{name}: link {link!r} has an inertia that is not positive semi-definite (principal moments {shown} "
                "kg m^2)"
            )
        if moments[0] + moments[1] < moments[2] - slack:
            raise RobotDescriptionError(
                f"{name}: link {link!r} has principal moments {shown} kg m^2 that break the triangle inequality "
                "(the two smaller must add up to at least the largest)"
            )


def _limit(joint, side: str) -> float:
    """A joint's lower or upper limit [rad]; +-pi where the description gives none (continuous joints)."""
    value = None if joint.type == "continuous" or joint.limit is None else getattr(joint.limit, side)
    if value is None:
        return -np.pi if side == "lower" else np.pi
    return float(value)


def _effort(joint) -> float:
    """A joint's torque limit [N m]; NaN where the description gives none."""
    value = None if joint.limit is None else joint.limit.effort
    return np.nan if value is None else float(value)


def _serial_order(joints, name: str) -> list[str]:
    """The joint names from the root outwards; a description that is not one chain is refused."""
    by_parent = {j.parent: j for j in joints}
    child_links = {j.child for j in joints}
    roots = [j for j in joints if j.parent not in child_links]
    if len(roots) != 1:
        raise RobotDescriptionError(f"{name}: the revolute joints do not form one serial chain")
    order, joint = [], roots[0]
    while joint is not None:
        order.append(joint.name)
        joint = by_parent.get(joint.child)
    if len(order) != len(joints):
        raise RobotDescriptionError(
            f"{name}: the revolute joints do not form one serial chain (fixed joints between them are not supported)"
        )
    return order


@functools.cache
def load_urdf(path: str, gravity: tuple[float, float, float]) -> RigidBodyModel:
    return RigidBodyModel(pathlib.Path(path), gravity)


class URDFArm(AbstractManipulator):
    """An n-joint arm from a URDF (see the module docstring for the parameters). A plant spread scales each
    link's spatial inertia by its own factor and adds its payload at the last link's frame origin."""

    model: RigidBodyModel = eqx.field(static=True)
    link_scale: Float[Array, " n"]
    payload: Float[Array, ""]
    armature: Float[Array, " n"]

    parameter_fields: ClassVar[tuple[str, ...]] = ("link_scale", "payload", "armature")

    @property
    def n_joints(self) -> int:
        return self.model.n

    @property
    def box_size(self) -> int:
        return int(np.shape(self.link_scale)[-1])  # the last axis: one factor per link, also on a batch

    def scaled(self, factors, payload) -> "URDFArm":
        return eqx.tree_at(lambda p: (p.link_scale, p.payload), self,
                           (self.link_scale * factors, self.payload + payload))

    def scaled_names(self) -> list[str]:
        return [f"{link} (spatial inertia)" for link in self.model.link_names]

    def casadi_forward_dynamics(self, ca, q, qd, tau):
        # The simulator's own expressions (adam's CRBA and RNEA through CasADi) with this plant's numbers in.
        M_fun, bias_fun = self.model.casadi_functions(self.link_scale, self.payload, self.armature)
        return ca.solve(M_fun(q), tau - bias_fun(q, qd))

    def baseline_twin(self) -> "AdamURDFArm":
        """The same arm with M and C qd + G by adam's JAX backend (the module docstring)."""
        return AdamURDFArm(model=self.model, link_scale=self.link_scale, payload=self.payload, armature=self.armature)

    def mass_matrix(self, q):
        return self.model.mass_matrix(q, self.link_scale, self.payload) + jnp.diag(self.armature)

    def bias(self, q, qd):
        return self.model.bias(q, qd, self.link_scale, self.payload)

    def gravity(self, q):
        return self.bias(q, jnp.zeros_like(q))

    def coriolis(self, q, qd):
        # C from the Christoffel symbols of M (autodiff): C_ij = sum_k c_ijk qd_k with
        # c_ijk = (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) / 2, the choice that makes Mdot - 2C skew.
        dM = jax.jacfwd(self.mass_matrix)(q)  # dM[i, j, k] = dM_ij / dq_k
        christoffel = 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 1, 0)))
        return jnp.einsum("ijk,k->ij", christoffel, qd)

    def potential_energy(self, q):
        """P(q) = -sum_k m_k g . c_k(q) with g the model's gravity vector, for the energy and gravity checks."""
        frames = self.model.link_frames(q)
        inertias = self.model.link_inertias
        masses = inertias[:, 0, 0] * self.link_scale
        # adam's spatial inertia is [[m I, m S(c)^T], [m S(c), ...]]: the first moment m c sits in its
        # lower-left block B = m S(c), as (B[2, 1], B[0, 2], B[1, 0]).
        first_moment = jnp.stack([inertias[:, 5, 1], inertias[:, 3, 2], inertias[:, 4, 0]], axis=1)
        first_moment = first_moment * self.link_scale[:, None]
        centres = frames[:, :3, :3] @ first_moment[..., None]  # world-frame first moments about each origin
        positions = masses[:, None] * frames[:, :3, 3] + centres[..., 0]
        positions = positions.at[-1].add(self.payload * frames[-1, :3, 3])
        g = self.model.kindyn.g[:3]
        return -jnp.sum(positions @ g)


class AdamURDFArm(URDFArm):
    """URDFArm with M and C qd + G by adam's JAX backend: the independent check and the baseline of
    robots/casadi_jax.py (benchmarks/robots.py)."""

    def mass_matrix(self, q):
        return self.model.adam_mass_matrix(q, self.link_scale, self.payload) + jnp.diag(self.armature)

    def bias(self, q, qd):
        return self.model.adam_bias(q, qd, self.link_scale, self.payload)
