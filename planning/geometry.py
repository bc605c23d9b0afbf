"""The paper's geometry-based planner (§3.3.3): straight-line Cartesian interpolation toward a goal.

Each call moves the TCP at most D_S metres along the straight line to the goal and turns it at most
D_S radians about the axis of the remaining rotation, so the geometry planner and the RL action share
one step-size bound.
"""

from __future__ import annotations

import numpy as np

from planning.transforms import matrix_to_rotvec, rotvec_to_matrix

__all__ = ["cartesian_step", "pose_error"]


def pose_error(current: np.ndarray, goal: np.ndarray) -> tuple[float, float]:
    """(position error in metres, rotation error in radians) between two poses."""
    dp = float(np.linalg.norm(goal[:3, 3] - current[:3, 3]))
    dr = float(np.linalg.norm(matrix_to_rotvec(goal[:3, :3] @ current[:3, :3].T)))
    return dp, dr


def cartesian_step(current: np.ndarray, goal: np.ndarray, step: float, rot_step: float | None = None) -> np.ndarray:
    """The next TCP pose on the straight line from ``current`` to ``goal``: at most ``step`` (D_S) metres
    and ``rot_step`` (default D_S) radians away from ``current``; the goal itself once it is that close."""
    if not step > 0:
        raise ValueError(f"step (D_S) must be a positive distance in metres, got {step!r}")
    rot_step = step if rot_step is None else rot_step
    delta = goal[:3, 3] - current[:3, 3]
    dist = float(np.linalg.norm(delta))
    out = np.eye(4)
    out[:3, 3] = goal[:3, 3] if dist <= step else current[:3, 3] + delta * (step / dist)
    rv = matrix_to_rotvec(goal[:3, :3] @ current[:3, :3].T)
    angle = float(np.linalg.norm(rv))
    if angle <= rot_step:
        out[:3, :3] = goal[:3, :3]
    else:
        out[:3, :3] = rotvec_to_matrix(rv * (rot_step / angle)) @ current[:3, :3]
    return out
