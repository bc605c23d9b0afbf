"""The adaptive controller's pure pieces, shared by the training environments, evaluation and the
planner core: the observation of Eq. 5, the RL action of Eq. 6 turned into a TCP goal, the geometry
planner's command, and the TCP goal turned into joint targets by the closed-form IK.

They read a ``CellView``: the few numbers the planner sees of a cell, whichever cell it is (the SAPIEN
twin's ``CellState``, the planner core's view of a twin-state message), so that none of them needs the
twin or SAPIEN.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from planning import zu3
from planning.kinematics import ik_tcp_nearest
from planning.scripted import PlannerObservation, ScriptState, resync, scripted_step
from planning.stages import Stage
from planning.transforms import apply_delta, down_pose, matrix_to_rotvec, with_proper_rotation

__all__ = ["CellView", "View", "OBS_DIM", "ACT_DIM", "WORKSPACE_LOW", "WORKSPACE_HIGH", "observation", "observation_batch", "rl_goal",
           "rl_goal_batch", "toward_batch", "WAYPOINT_REACH", "WAYPOINT_STEPS", "GeometryController", "JointMotion", "limit_joint_step", "scale_joint_step", "max_joint_step",
           "MAX_JOINT_STEP"]

OBS_DIM = 24  # Eq. 5: P_g (6), P_t (6), P_o (6), P_p (3), D_ro, D_gt, D_gp
ACT_DIM = 7   # Eq. 6: Δx, Δy, Δz, ΔRx, ΔRy, ΔRz, gripper
# A safety envelope for the policy's TCP goals: above the table, inside the cell, out of the cylinder
# around the base axis, where small TCP moves need large shoulder turns (the shoulder singularity), and
# no higher than 36 cm, above which the arm near the base stretches toward its elbow singularity.
WORKSPACE_LOW = np.array([0.10, -0.50, 0.012])
WORKSPACE_HIGH = np.array([0.65, 0.50, 0.36])
MIN_RADIUS = 0.25
# The policy avoids; the geometry planner manipulates. Below this height the policy may not lower the
# TCP, and within NEAR_TARGET of the target it may only raise it straight up, so that avoidance never
# drags the gripper through the fixtures and the objects on the table.
RL_FLOOR = 0.10
NEAR_TARGET = 0.06

_CENTRE = np.array([0.35, 0.0, 0.15])
_SCALE = 0.3  # metres to about unit range
_DOWN = down_pose(np.zeros(3))[:3, :3]
_NO_OBSTACLE = np.array([0.35, 0.0, 1.0])  # where an absent obstacle 'is': far above the cell


class CellView(Protocol):
    """What the planner reads of a cell after a control step (poses 4x4, world frame; distances in m)."""

    tcp_pose: np.ndarray
    grasp_pose: np.ndarray            # where the TCP must meet the target (P_t)
    obstacle_pose: np.ndarray | None  # None: no obstacle in the cell
    goal_position: np.ndarray         # the placing area of D_gp
    d_ro: float
    d_gt: float
    d_gp: float
    stage: int


@dataclass(frozen=True)
class View:
    """A ``CellView`` built from numbers that came from elsewhere (a twin-state message)."""

    tcp_pose: np.ndarray
    grasp_pose: np.ndarray
    obstacle_pose: np.ndarray | None
    goal_position: np.ndarray
    d_ro: float
    d_gt: float
    d_gp: float
    stage: int


def _pose6(pose: np.ndarray, down: bool = True) -> np.ndarray:
    """Position (centred, scaled) and orientation as a rotation vector, relative to pointing down for
    gripper-like poses (``down``), so that the usual poses sit near zero and far from the rotation
    vector's π wrap. Batched over (..., 4, 4)."""
    rel = np.swapaxes(_DOWN, -1, -2) @ pose[..., :3, :3] if down else pose[..., :3, :3]
    return np.concatenate([(pose[..., :3, 3] - _CENTRE) / _SCALE, matrix_to_rotvec(rel) / np.pi], axis=-1)


def observation_batch(tcp_pose: np.ndarray, target_pose: np.ndarray, obstacle_pose: np.ndarray | None,
                      goal_position: np.ndarray, d_ro: np.ndarray, d_gt: np.ndarray, d_gp: np.ndarray) -> np.ndarray:
    """Eq. 5 for N cells at once: P_g, P_t, P_o, P_p, then D_ro, D_gt, D_gp in units of 0.3 m, clipped
    to [0, 3]. An absent obstacle sits far above the cell."""
    n = len(tcp_pose)
    if obstacle_pose is None:
        obstacle = np.tile(np.concatenate([(_NO_OBSTACLE - _CENTRE) / _SCALE, np.zeros(3)]), (n, 1))
    else:
        obstacle = _pose6(obstacle_pose, down=False)
    distances = np.clip(np.stack([d_ro, d_gt, d_gp], axis=-1) / _SCALE, 0.0, 3.0)
    return np.concatenate([_pose6(tcp_pose), _pose6(target_pose), obstacle, (goal_position - _CENTRE) / _SCALE,
                           distances], axis=-1).astype(np.float32)


def observation(state: CellView) -> np.ndarray:
    """Eq. 5 for one cell state (see ``observation_batch``). P_t is the target's grasp pose: where and
    how the gripper must meet the target (a cube's yaw, a handle's position), the same for every task."""
    obstacle = None if state.obstacle_pose is None else state.obstacle_pose[None]
    return observation_batch(state.tcp_pose[None], state.grasp_pose[None], obstacle, state.goal_position[None],
                             np.array([state.d_ro]), np.array([state.d_gt]), np.array([state.d_gp]))[0]


def rl_goal_batch(tcp_pose: np.ndarray, action: np.ndarray, d_s: float, holding: np.ndarray | bool = False,
                  d_gt: np.ndarray | float = 0.0, floor: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6-8 for N cells: actions in [-1, 1]^7 scaled to ±D_S metres and ±D_S radians about the TCP,
    applied to the measured TCP poses and kept in the workspace envelope; the last entry opens (> 0).
    An interlock keeps the gripper closed while it ``holding`` a grabbed target (stage Executing of a
    grab task): the avoiding policy never drops the part it carries.

    ``floor``: the adaptive split's rule that the policy avoids and the geometry planner manipulates (no
    lowering below RL_FLOOR, straight up only near the target). A policy that acts on every step (mode
    ``pure``) must reach the table itself, so it goes without: with the floor no pure policy could ever
    grasp, press or push anything, whatever its training budget."""
    a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
    goal = apply_delta(tcp_pose, a[..., :3] * d_s, a[..., 3:6] * d_s)
    goal[..., :3, 3] = np.clip(goal[..., :3, 3], WORKSPACE_LOW, WORKSPACE_HIGH)
    radius = np.linalg.norm(goal[..., :2, 3], axis=-1, keepdims=True)
    goal[..., :2, 3] *= np.maximum(1.0, MIN_RADIUS / np.maximum(radius, 1e-9))
    if floor:
        # A centimetre of slack for the twin's tracking error.
        low = (tcp_pose[..., 2, 3] < RL_FLOOR - 0.01) & (np.asarray(d_gt) < NEAR_TARGET)
        goal[..., 2, 3] = np.maximum(goal[..., 2, 3], np.minimum(tcp_pose[..., 2, 3], RL_FLOOR))
        goal[low, :2, 3] = tcp_pose[low, :2, 3]
        goal[low, :3, :3] = tcp_pose[low, :3, :3]
    return goal, (a[..., 6] > 0.0) & ~np.asarray(holding)


# Luijckers et al.'s actions ("Improved PPO"): the policy names a waypoint up to WAYPOINT_REACH from the TCP (metres,
# and radians about it), and the straight-line planner reaches it in steps of at most D_S, for at most
# WAYPOINT_STEPS cell steps: one agent step of the semi-MDP.
WAYPOINT_REACH = 0.1
WAYPOINT_STEPS = 3


def toward_batch(tcp_pose: np.ndarray, waypoint: np.ndarray, d_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The next TCP goal on the straight line from ``tcp_pose`` to ``waypoint`` (N, 4, 4): at most ``d_s`` of travel,
    the rotation turned by the same share of the way; and whether the TCP is already there (within 1 mm)."""
    delta = waypoint[..., :3, 3] - tcp_pose[..., :3, 3]
    dist = np.linalg.norm(delta, axis=-1)
    turn = matrix_to_rotvec(waypoint[..., :3, :3] @ np.swapaxes(tcp_pose[..., :3, :3], -1, -2))
    share = np.minimum(1.0, d_s / np.maximum(dist, 1e-12))[..., None]
    goal = apply_delta(tcp_pose, delta * share, turn * share)
    return goal, (dist < 1e-3) & (np.linalg.norm(turn, axis=-1) < 1e-3)


def rl_goal(state: CellView, action: np.ndarray, d_s: float, grasp_task: bool,
            floor: bool = True) -> tuple[np.ndarray, bool]:
    """``rl_goal_batch`` for one cell state."""
    holding = np.array([grasp_task and state.stage == Stage.EXECUTING])
    goal, gripper_open = rl_goal_batch(state.tcp_pose[None], np.asarray(action)[None], d_s, holding,
                                       np.array([state.d_gt]), floor)
    return goal[0], bool(gripper_open[0])


@dataclass
class GeometryController:
    """The scripted stage machine with the straight-line planner, resynchronised with the stage each
    time it takes over again."""

    task: str
    d_s: float
    script: ScriptState = ScriptState()

    def command(self, state: CellView) -> tuple[np.ndarray, bool, str]:
        return self.command_from(state.tcp_pose, state.grasp_pose, state.goal_position, state.stage)

    def command_from(self, tcp_pose: np.ndarray, grasp_pose: np.ndarray, goal_position: np.ndarray,
                     stage: int) -> tuple[np.ndarray, bool, str]:
        """The next TCP goal, gripper command and phase name."""
        obs = PlannerObservation(tcp_pose, grasp_pose, goal_position)
        self.script = resync(self.task, self.script, int(stage), obs)
        self.script, goal, gripper_open, phase = scripted_step(self.task, self.script, obs, self.d_s)
        return goal, gripper_open, phase


# The most a joint may move in one 50 ms control step: its rated speed. Where the nearest IK solution
# needs more (another branch: a wrist or elbow flip), the arm gets there over several steps instead of
# swinging in one, as a speed-limited controller would.
MAX_JOINT_STEP = zu3.VELOCITY / zu3.CONTROL_HZ


def max_joint_step(speed_cap: float = 0.0) -> np.ndarray:
    """The most each joint may move in one control step: its rated speed, or ``speed_cap`` (rad/s, on every
    joint) where that is lower; 0 is the rated speeds (``MAX_JOINT_STEP`` itself). A real controller's servo
    limit can be below the rated speeds (JAKA's 180 deg/s, docs/jaka-protocol.md), and the cubic a driver
    runs between two targets peaks above their average speed: the cap keeps its peak inside that limit."""
    if not speed_cap:
        return MAX_JOINT_STEP
    return np.minimum(zu3.VELOCITY, float(speed_cap)) / zu3.CONTROL_HZ


def limit_joint_step(q_new: np.ndarray, q_current: np.ndarray, max_step: np.ndarray = MAX_JOINT_STEP) -> np.ndarray:
    """q_new, or as far toward it from q_current as ``max_step`` (default ``MAX_JOINT_STEP``) allows on each joint."""
    q_current = np.asarray(q_current)
    return q_current + np.clip(np.asarray(q_new) - q_current, -max_step, max_step)


def scale_joint_step(q_new: np.ndarray, q_current: np.ndarray, max_step: np.ndarray = MAX_JOINT_STEP) -> np.ndarray:
    """As far toward q_new from q_current as ``max_step`` allows, every joint by the same fraction: the step keeps
    its direction in joint space, so the TCP stays near its line (a clip per joint bends it: the joints that are
    not limited arrive first)."""
    q_current = np.asarray(q_current)
    d = np.asarray(q_new) - q_current
    over = np.max(np.abs(d) / max_step)
    return q_current + d / over if over > 1.0 else q_current + d


@dataclass
class JointMotion:
    """Joint targets for TCP goals, one control step at a time, speed-limited. A move that needs more
    than one step's travel (the nearest solution lies on another IK branch) is carried through in joint
    space before new goals are taken: half a branch change, re-solved from the half-way joints, would
    pick the old branch again and the arm would rock between the two. The carried move advances the
    command, not the measured joints, so an arm held back by a contact cannot stall it. Near the table
    (TCP below RL_FLOOR) moves are never carried blind: there the gripper is among the objects.
    ``speed_cap``: the joint speed cap of ``max_joint_step`` (rad/s; 0: the rated speeds, each step limited
    from the measured joints alone, as the twin has always run); with a cap, each step is also limited from
    the target the robot runs (``executed``, which a real robot's state names; the last command where it has
    not said): a controller limits the speed between the targets it is given, and the measured joints lag
    them (or stop at a contact). Under a cap most steps are limited, so they are scaled as a whole
    (``scale_joint_step``): a clip per joint bent the TCP's path by 1-2 cm on a fast descent, into the part
    below it. Without one, the clip per joint the twin has always run."""

    speed_cap: float = 0.0
    pending: np.ndarray | None = None
    last: np.ndarray | None = None
    executed: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.max_step = max_joint_step(self.speed_cap)

    def command(self, tcp_goal: np.ndarray, q_current: np.ndarray, tcp_z: float = 1.0) -> np.ndarray | None:
        if self.pending is not None and tcp_z < RL_FLOOR:
            self.pending = None
        if self.pending is not None:
            q = self._limit(self.pending, self.last if self.last is not None else q_current)
            q = self._from_running(q)
            if np.array_equal(q, self.pending):
                self.pending = None
            self.last = q
            return q
        result = ik_tcp_nearest(with_proper_rotation(tcp_goal), q_current)  # float32 poses drift ~1e-6
        if not result.reachable:
            return None
        if np.any(np.abs(result.q - q_current) > self.max_step) and tcp_z >= RL_FLOOR:
            self.pending = result.q
        self.last = self._from_running(self._limit(result.q, q_current))
        return self.last

    def _from_running(self, q: np.ndarray) -> np.ndarray:
        """Under a cap, q kept within one step of the target the robot runs (without a cap, q itself)."""
        if not self.speed_cap:
            return q
        running = self.executed if self.executed is not None else self.last
        return q if running is None else scale_joint_step(q, running, self.max_step)

    def _limit(self, q_new: np.ndarray, q_from: np.ndarray) -> np.ndarray:
        return (scale_joint_step if self.speed_cap else limit_joint_step)(q_new, q_from, self.max_step)
