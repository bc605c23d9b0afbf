"""Kinematic facts of the JAKA Zu3 and its gripper: the one place they are written down.

Both the numpy kinematics (``planning.kinematics``) and the SAPIEN twin's generated URDF
(``twin.robot``) are built from these numbers, so that FK and the simulator cannot drift apart.
Values come from the maker's public URDF (metres, radians, parent -> child).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "JointSpec",
    "JOINTS",
    "JOINT_NAMES",
    "LOWER",
    "UPPER",
    "VELOCITY",
    "TCP_OFFSET",
    "GRIPPER_STROKE",
    "FINGER_TRAVEL",
    "HOME_Q",
    "HOME_TCP",
    "CONTROL_HZ",
    "CONTROL_PERIOD",
]


@dataclass(frozen=True)
class JointSpec:
    """One revolute joint: origin of the child frame in the parent frame, rotation axis z."""

    name: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    lower: float
    upper: float
    velocity: float


_HALF_PI = math.pi / 2

JOINTS: tuple[JointSpec, ...] = (
    JointSpec("joint_1", (0.0, 0.0, 0.15055), (0.0, 0.0, 0.0), -6.28, 6.28, 3.14),
    JointSpec("joint_2", (0.0, 0.0, 0.0), (_HALF_PI, 0.0, 0.0), -1.48, 4.62, 3.14),
    JointSpec("joint_3", (0.248, 0.0, 0.0), (0.0, 0.0, 0.0), -3.05, 3.05, 3.14),
    JointSpec("joint_4", (0.228, 0.0, -0.115), (0.0, 0.0, 0.0), -1.48, 4.62, 3.84),
    JointSpec("joint_5", (0.0, -0.1175, 0.0), (_HALF_PI, 0.0, 0.0), -6.28, 6.28, 3.84),
    JointSpec("joint_6", (0.0, 0.1065, 0.0), (-_HALF_PI, 0.0, 0.0), -6.28, 6.28, 3.84),
)

JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
LOWER = np.array([j.lower for j in JOINTS])
UPPER = np.array([j.upper for j in JOINTS])
VELOCITY = np.array([j.velocity for j in JOINTS])

# The cell's control rate: the planner sends the controller one joint command every 50 ms.
CONTROL_HZ = 20
CONTROL_PERIOD = 1.0 / CONTROL_HZ  # s

# The tool centre point (between the fingertips of the two-finger gripper) along the flange's z axis.
TCP_OFFSET = 0.100
# Two-finger parallel gripper (CTEK CTP2F50 class): 50 mm stroke, each finger travels half of it.
GRIPPER_STROKE = 0.050
FINGER_TRAVEL = GRIPPER_STROKE / 2

# The ready pose: elbow up, gripper pointing down, TCP at (0.30, 0, 0.30) with the fingers closing
# along world x (IK of that pose; tests check it).
HOME_TCP = (0.30, 0.0, 0.30)
HOME_Q = np.array([-0.393403, 1.730782, -1.221723, 1.061738, 1.570796, -1.964199])
