"""The adaptive planner of the paper (§3.3) for one episode of one cell: each control step, the
switch distance in force from D_ro and its closing speed, the mode (geometry while D_ro is above it, the
policy otherwise), the TCP goal of that mode, and the joint targets that reach it at the joints' speed.

The SAPIEN training environment and the planner core drive this one object, so the arm moves the same in
training, evaluation, a live session and its replay. The policy itself stays outside: the environment's
agent or the core's loaded policy supplies the action for ``policy_goal``.
"""

from __future__ import annotations

import numpy as np

from planning.adaptive import DroHistory, Mode, drives_geometry, switch_distance, zone_floor_at
from planning.control import CellView, GeometryController, JointMotion, rl_goal
from planning.stages import GRASP_TASKS

__all__ = ["AdaptivePlanner"]


class AdaptivePlanner:
    """``params``: the planner parameters (``mode``, D_T ``d_t``, D_F ``d_f``, D_S ``d_s``, ``task_zone``,
    ``joint_speed_cap``; ``twincell.spec.PlannerParams``, validated there). Make one per episode."""

    def __init__(self, task: str, params) -> None:
        self.task, self.params = task, params
        self.grasp_task = task in GRASP_TASKS
        self.geometry = GeometryController(task, params.d_s)
        self.joints = JointMotion(self._speed_cap())
        self.d_ro = DroHistory()  # this episode's D_ro, for the closing speed

    def observe(self, view: CellView) -> float:
        """Take the cell's state after a control step (once per step, in order); the switch distance in
        force for it: D_T, or less within the task zone (``planning.adaptive``)."""
        p = self.params
        self.d_ro.push(view.d_ro)
        floor = zone_floor_at(view.tcp_pose[2, 3], p.zone_floor, p.d_f)
        return switch_distance(p.d_t, view.stage, view.d_gt, view.d_gp, floor, p.task_zone,
                               float(self.d_ro.closing()[0]))

    def mode(self, view: CellView, d_switch: float) -> Mode:
        """Who drives the next step: fixed in the pure and geometry modes, D_ro against ``d_switch`` in
        the adaptive one."""
        return Mode.GEOMETRY if bool(drives_geometry(self.params.mode, view.d_ro, d_switch)) else Mode.RL

    def geometry_goal(self, view: CellView) -> tuple[np.ndarray, bool, str]:
        """The geometry planner's next TCP goal, gripper command and phase name."""
        return self.geometry.command_from(view.tcp_pose, view.grasp_pose, view.goal_position, view.stage)

    def policy_goal(self, view: CellView, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """The policy's action (Eq. 6) as a TCP goal in the safety envelope, and the gripper command."""
        return rl_goal(view, action, self.params.d_s, self.grasp_task, floor=self.params.mode != "pure")

    def joint_targets(self, tcp_goal: np.ndarray, q_now: np.ndarray, tcp_z: float) -> np.ndarray | None:
        """Joint targets toward ``tcp_goal`` within one step's joint travel; None where IK has no solution."""
        return self.joints.command(tcp_goal, q_now, tcp_z)

    def robot_runs(self, joint_targets: np.ndarray) -> None:
        """The robot reports that it runs these targets (one of this planner's commands): under a joint speed cap
        the next step is limited from them, not from a command the robot never ran (one that came too late)."""
        self.joints.executed = np.asarray(joint_targets, float)

    def hold_target(self, q_now: np.ndarray) -> np.ndarray:
        """Where to hold the arm (a halt, or a goal IK cannot reach): at its measured joints, as the twin has
        always done; under a joint speed cap (a real robot) at the target it runs, where known: the measured
        joints lag it, and going back to them would be a step against the motion."""
        running = self.joints.executed if self._speed_cap() else None
        return np.asarray(q_now if running is None else running, float).copy()

    def hold(self) -> None:
        """The arm is held (a safety halt): a move it was carrying through is not carried on afterwards."""
        running = self.joints.executed
        self.joints = JointMotion(self._speed_cap())
        self.joints.executed = running  # the robot still runs it

    def _speed_cap(self) -> float:
        """The joint speed cap of the parameters (rad/s; 0, the rated speeds, for parameters without one)."""
        return float(getattr(self.params, "joint_speed_cap", 0.0))
