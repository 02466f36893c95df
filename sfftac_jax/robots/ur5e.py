"""The Universal Robots UR5e (6 joints), from its published kinematic and inertial parameters.

Sources:

- Kinematics, joint ranges and inertial parameters: MuJoCo Menagerie's `universal_robots_ur5e/ur5e.xml`
  (BSD-3-Clause, (c) Google DeepMind), derived from Universal Robots' `ur_e_description` URDF
  (ros-industrial/universal_robot, BSD-3-Clause). Menagerie's fixed base body (turned by 90 degrees about
  the vertical, which does not enter the joint-space dynamics) is folded into the first link's frame.
- Torque limits: Universal Robots' published maximum joint torques, 150 N m (size-3 joints: shoulder pan,
  shoulder lift, elbow) and 28 N m (size-1 wrist joints), as in Menagerie.
- Armature 0.1 kg m^2 per joint: Menagerie's value. Damping and friction loss: this project's choice,
  1 / 0.5 N m s / rad and 1 / 0.2 N m (size 3 / size 1). Menagerie's damping (200 and 15 N m s / rad) was set
  for its position servos: at 1 rad/s it exceeds the joints' torque limits.

The reference: every joint follows the paper's exponential profile from Q_START (Menagerie's home pose) to
Q_FINAL [rad], a move of 0.5 rad per joint. The joint ranges are +-2 pi (the elbow +-pi); the project's
initial states are drawn in their part inside [-pi, pi].

`python -m sfftac_jax.robots.ur5e` rewrites sfftac_jax/robots/data/ur5e.urdf and ur5e.xml.
"""

import math
import pathlib

import numpy as np

from .description import Link, inertia_about_com, rotation, write

_BIG = dict(armature=0.1, damping=1.0, frictionloss=1.0)
_SMALL = dict(armature=0.1, damping=0.5, frictionloss=0.2)
_TURN = (-6.28319, 6.28319)
_Y = (0, 1, 0)


def _diag(i):
    return (i[0], i[1], i[2], 0.0, 0.0, 0.0)


# Menagerie's base body: quat (1, 0, 0, 1) at the origin; the shoulder link at (0, 0, 0.163) in it.
_BASE_QUAT = np.array([1.0, 0.0, 0.0, 1.0]) / math.sqrt(2.0)
_SHOULDER_POS = tuple(rotation(_BASE_QUAT) @ np.array([0.0, 0.0, 0.163]))

LINKS = (
    Link("shoulder_link", "shoulder_pan_joint", _SHOULDER_POS, tuple(_BASE_QUAT), (0, 0, 1), _TURN, 150.0, 3.7,
         (0, 0, 0), _diag((0.0102675, 0.0102675, 0.00666)), **_BIG),
    Link("upper_arm_link", "shoulder_lift_joint", (0, 0.138, 0), (1, 0, 1, 0), _Y, _TURN, 150.0, 8.393,
         (0, 0, 0.2125), _diag((0.133886, 0.133886, 0.0151074)), **_BIG),
    Link("forearm_link", "elbow_joint", (0, -0.131, 0.425), (1, 0, 0, 0), _Y, (-3.1415, 3.1415), 150.0, 2.275,
         (0, 0, 0.196), _diag((0.0311796, 0.0311796, 0.004095)), **_BIG),
    Link("wrist_1_link", "wrist_1_joint", (0, 0, 0.392), (1, 0, 1, 0), _Y, _TURN, 28.0, 1.219,
         (0, 0.127, 0), _diag((0.0025599, 0.0025599, 0.0021942)), **_SMALL),
    Link("wrist_2_link", "wrist_2_joint", (0, 0.127, 0), (1, 0, 0, 0), (0, 0, 1), _TURN, 28.0, 1.219,
         (0, 0, 0.1), _diag((0.0025599, 0.0025599, 0.0021942)), **_SMALL),
    Link("wrist_3_link", "wrist_3_joint", (0, 0, 0.1), (1, 0, 0, 0), _Y, _TURN, 28.0, 0.1889,
         (0, 0.0771683, 0), inertia_about_com(0.1889, (0.000132134, 9.90863e-05, 9.90863e-05), (1, 0, 0, 1)),
         **_SMALL),
)

Q_START = (-1.5708, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
Q_FINAL = (-1.0708, -1.0708, 1.0708, -1.0708, -1.0708, 0.5)

SOURCE = ("MuJoCo Menagerie's ur5e.xml (BSD-3-Clause; from Universal Robots' ur_e_description), "
          "UR's maximum joint torques (sfftac_jax/robots/ur5e.py)")

if __name__ == "__main__":
    write("sfftac_jax.robots.ur5e", "ur5e", LINKS, pathlib.Path(__file__).parent / "data")
