"""The adaptive switch (paper §3.3.1): geometry far from the obstacle, the RL policy near it.

The paper switches on D_ro alone: the straight line while D_ro > D_T, the policy otherwise. Its policy
also approaches and manipulates; ours only avoids (it may not lower the gripper below
``learn.control.RL_FLOOR``), so with D_ro ≤ D_T the gripper never reached a target that a slowly
drifting plate kept within D_T of it (the 2D overtimes). The task zone closes that gap: within
``task_zone`` metres of where the stage's manipulation happens (the grasp while approaching and
manipulating, D_gt; the goal while executing, D_gp) the switch distance is the reward's safety distance
D_F instead of D_T, i.e. the straight line is kept there until the obstacle is as close as the policy
was trained to be penalised for (Eq. 11). ``task_zone = 0`` is the paper's rule.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

__all__ = ["Mode", "choose_mode", "switch_distance", "geometry_mask", "TASK_ZONE"]

TASK_ZONE = 0.15  # m: the task zone's radius about the grasp (stages 1-2) or the goal (stage 3)
_EXECUTING = 3  # twin.tasks.Stage.EXECUTING (planning/ does not import the twin)


class Mode(str, Enum):
    GEOMETRY = "geometry"
    RL = "rl"


def _check(d_t: float, d_f: float, task_zone: float) -> None:
    if not d_t > 0:
        raise ValueError(f"switch distance D_T must be a positive distance in metres, got {d_t!r}")
    if not d_f > 0:
        raise ValueError(f"safety distance D_F must be a positive distance in metres, got {d_f!r}")
    if not task_zone >= 0:
        raise ValueError(f"task_zone must be a radius in metres, >= 0 (0: the paper's switch), got {task_zone!r}")


def switch_distance(d_t: float, stage=0, d_gt=np.inf, d_gp=np.inf, d_f: float = 0.18, task_zone: float = 0.0):
    """The switch distance in force: D_T, or min(D_F, D_T) within ``task_zone`` of the stage's
    manipulation point. Broadcasts over arrays of stages and distances (many cells at once)."""
    _check(d_t, d_f, task_zone)
    d_task = np.where(np.asarray(stage) >= _EXECUTING, d_gp, d_gt)
    near = d_task < task_zone
    out = np.where(near, min(d_f, d_t), d_t)
    return float(out) if out.ndim == 0 else out


def geometry_mask(d_ro, d_t: float, stage=0, d_gt=np.inf, d_gp=np.inf, d_f: float = 0.18,
                  task_zone: float = 0.0) -> np.ndarray:
    """True where the geometry planner drives: D_ro above the switch distance in force."""
    return np.asarray(d_ro) > switch_distance(d_t, stage, d_gt, d_gp, d_f, task_zone)


def choose_mode(d_ro: float, d_t: float, stage: int = 0, d_gt: float = np.inf, d_gp: float = np.inf,
                d_f: float = 0.18, task_zone: float = 0.0) -> Mode:
    """GEOMETRY while D_ro is above the switch distance in force (the straight line is safe to take), RL
    otherwise. With the defaults this is the paper's rule: D_ro > D_T."""
    return Mode.GEOMETRY if bool(geometry_mask(d_ro, d_t, stage, d_gt, d_gp, d_f, task_zone)) else Mode.RL
