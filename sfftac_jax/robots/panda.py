"""The Franka Emika Panda (7 joints, without its hand), from its published kinematic and inertial parameters.

Sources:

- Kinematics, joint ranges and inertial parameters (mass, centre of mass and inertia of each link): MuJoCo
  Menagerie's `franka_emika_panda/panda_nohand.xml` (Apache-2.0, (c) Google DeepMind), whose inertial
  parameters are Franka Emika's `franka_description/robots/inertial.yaml` (franka_ros, Apache-2.0). The
  numbers are copied as published.
- Torque limits: Franka Emika's datasheet, 87 N m (joints 1-4) and 12 N m (joints 5-7), as in Menagerie.
- Armature 0.1 kg m^2 and damping 1 N m s / rad per joint: Menagerie's values.
- Friction loss: this project's choice (the datasheet gives none): 0.3 N m on joints 1-4, 0.1 N m on 5-7,
  dry friction of the order a harmonic drive shows; docs/robots.md has its effect.

The reference: every joint follows the paper's exponential profile from Q_START to Q_FINAL [rad], a move
of 0.5-0.8 rad per joint around Franka's ready pose, inside every joint range.

`python -m sfftac_jax.robots.panda` rewrites sfftac_jax/robots/data/panda.urdf and panda.xml.
"""

import pathlib

from .description import Link, write

_J = dict(armature=0.1, damping=1.0)
_WIDE = (-2.8973, 2.8973)

LINKS = (
    Link("link1", "joint1", (0, 0, 0.333), (1, 0, 0, 0), (0, 0, 1), _WIDE, 87.0, 4.970684,
         (0.003875, 0.002081, -0.04762), (0.70337, 0.70661, 0.0091170, -0.00013900, 0.0067720, 0.019169),
         frictionloss=0.3, **_J),
    Link("link2", "joint2", (0, 0, 0), (1, -1, 0, 0), (0, 0, 1), (-1.7628, 1.7628), 87.0, 0.646926,
         (-0.003141, -0.02872, 0.003495), (0.0079620, 2.8110e-2, 2.5995e-2, -3.925e-3, 1.0254e-2, 7.04e-4),
         frictionloss=0.3, **_J),
    Link("link3", "joint3", (0, -0.316, 0), (1, 1, 0, 0), (0, 0, 1), _WIDE, 87.0, 3.228604,
         (2.7518e-2, 3.9252e-2, -6.6502e-2), (3.7242e-2, 3.6155e-2, 1.083e-2, -4.761e-3, -1.1396e-2, -1.2805e-2),
         frictionloss=0.3, **_J),
    Link("link4", "joint4", (0.0825, 0, 0), (1, 1, 0, 0), (0, 0, 1), (-3.0718, -0.0698), 87.0, 3.587895,
         (-5.317e-2, 1.04419e-1, 2.7454e-2), (2.5853e-2, 1.9552e-2, 2.8323e-2, 7.796e-3, -1.332e-3, 8.641e-3),
         frictionloss=0.3, **_J),
    Link("link5", "joint5", (-0.0825, 0.384, 0), (1, -1, 0, 0), (0, 0, 1), _WIDE, 12.0, 1.225946,
         (-1.1953e-2, 4.1065e-2, -3.8437e-2), (3.5549e-2, 2.9474e-2, 8.627e-3, -2.117e-3, -4.037e-3, 2.29e-4),
         frictionloss=0.1, **_J),
    Link("link6", "joint6", (0, 0, 0), (1, 1, 0, 0), (0, 0, 1), (-0.0175, 3.7525), 12.0, 1.666555,
         (6.0149e-2, -1.4117e-2, -1.0517e-2), (1.964e-3, 4.354e-3, 5.433e-3, 1.09e-4, -1.158e-3, 3.41e-4),
         frictionloss=0.1, **_J),
    Link("link7", "joint7", (0.088, 0, 0), (1, 1, 0, 0), (0, 0, 1), _WIDE, 12.0, 7.35522e-01,
         (1.0517e-2, -4.252e-3, 6.1597e-2), (1.2516e-2, 1.0027e-2, 4.815e-3, -4.28e-4, -1.196e-3, -7.41e-4),
         frictionloss=0.1, **_J),
)

Q_START = (0.0, -0.5, 0.0, -2.2, 0.0, 1.6, 0.0)
Q_FINAL = (0.8, 0.2, 0.6, -1.6, 0.6, 2.2, 0.8)

SOURCE = ("MuJoCo Menagerie's panda_nohand.xml (Apache-2.0; inertias from franka_ros inertial.yaml), "
          "Franka's torque limits (sfftac_jax/robots/panda.py)")

if __name__ == "__main__":
    write("sfftac_jax.robots.panda", "panda", LINKS, pathlib.Path(__file__).parent / "data")
