"""The stage machine of paper Table 1 (Approaching → Manipulating → Executing) and the events of one
step, which the reward pays (Eqs. 13-16). One copy for the SAPIEN twin, the kinematic training cell and
the planner core: the stage a cell reports and the events it is rewarded for must mean the same in all
three, or a policy trained in one is judged by another's rules.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TASK_NAMES", "GRASP_TASKS", "Stage", "STAGE_NAMES", "next_stage", "StepEvents", "step_events"]

TASK_NAMES = ("pick_place", "drawer_open", "light_switch", "button_press", "cube_push")
GRASP_TASKS = ("pick_place", "drawer_open", "light_switch")  # grab the target in stage 2; the others touch it


class Stage:
    """Stages of paper Table 1 (ints, as messages and arrays carry them)."""

    APPROACHING = 1
    MANIPULATING = 2
    EXECUTING = 3


STAGE_NAMES = {Stage.APPROACHING: "approaching", Stage.MANIPULATING: "manipulating", Stage.EXECUTING: "executing"}


def next_stage(stage, arrived, manipulated, d_gt, grasp_task: bool):
    """Table 1's stages from the state, one stage at a time: Approaching until the gripper arrives
    (D_gt < 3 mm), Manipulating until the target is grabbed with both fingers (or touched), then
    Executing. Losing a grabbed target drops back to Manipulating, or to Approaching once the gripper
    is more than 2 cm from it; a touch task stays in Executing. Scalars or arrays (one per cell)."""
    stage, arrived, manipulated = np.asarray(stage), np.asarray(arrived), np.asarray(manipulated)
    near = arrived | (np.asarray(d_gt) < 0.02)
    from_1 = np.where(arrived | manipulated, Stage.MANIPULATING, Stage.APPROACHING)
    from_2 = np.where(manipulated, Stage.EXECUTING, np.where(near, Stage.MANIPULATING, Stage.APPROACHING))
    if grasp_task:
        from_3 = np.where(manipulated, Stage.EXECUTING, np.where(near, Stage.MANIPULATING, Stage.APPROACHING))
    else:
        from_3 = np.full_like(stage, Stage.EXECUTING)
    out = np.where(stage == Stage.APPROACHING, from_1, np.where(stage == Stage.MANIPULATING, from_2, from_3))
    return int(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class StepEvents:
    """The events of one step: each phase reward is paid once, on the step it happens (bools, or
    boolean arrays with one entry per environment)."""

    collided: bool = False
    arrived: bool = False       # P_Arrive: D_gt < 3 mm reached (entering stage 2)
    manipulated: bool = False   # P_Manipulate: grabbed or touched (entering stage 3)
    finished: bool = False      # P_Finish: the task's success predicate became true


def step_events(stage_before, stage, finished, collided=False, collided_before=False) -> StepEvents:
    """The events of the step from ``stage_before`` to ``stage``: arriving is entering stage 2 from 1,
    manipulating is entering stage 3; a collision counts on the step it starts. Scalars or arrays."""
    stage_before, stage = np.asarray(stage_before), np.asarray(stage)
    arrived = (stage >= Stage.MANIPULATING) & (stage_before == Stage.APPROACHING)
    manipulated = (stage == Stage.EXECUTING) & (stage_before < Stage.EXECUTING)
    collided = np.asarray(collided) & ~np.asarray(collided_before)
    if arrived.ndim == 0:
        return StepEvents(collided=bool(collided), arrived=bool(arrived), manipulated=bool(manipulated),
                          finished=bool(finished))
    return StepEvents(collided=collided, arrived=arrived, manipulated=manipulated, finished=np.asarray(finished))
