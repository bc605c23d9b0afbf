"""A vectorised kinematic model of the cell for fast training: N cells stepped at once in numpy.

The arm goes exactly where IK puts it (the twin's stiff drives track to well under a millimetre), at once or,
with ``CellFidelity.speed_limit``, at the joints' rated speed as in the twin; the obstacle follows the same rail
function as the twin, D_ro uses the same key vertices, and collision is the robot's collision boxes against the
obstacle box. The fixtures are modelled kinematically: a grabbed object rides with the gripper, the drawer opens
as far as the gripper pulls it, the switch follows the gripper around its pivot, the button goes down under the
fingertips, the cube is pushed ahead of the fingers (and, with ``CellFidelity.contacts``, pick_place's part is taken
only from between the fingers, and fingers landing on the cube knock it over). Evaluation runs in the SAPIEN twin;
this model exists so that training fits the budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from learn.fidelity import CellFidelity
from planning import zu3
from planning.control import MAX_JOINT_STEP, RL_FLOOR, limit_joint_step
from planning.kinematics import fk_frames, ik_nearest_batch, tcp_to_flange
from twin import distance
from twin.obstacle import OBSTACLE_SHAPES, rail_position, sample_motion
from twin.robot import box_poses, collision_boxes, link_frames
from planning.stages import GRASP_TASKS, Stage, next_stage
from twin.tasks import (BICYL_HALF_HEIGHT, CUBE_HALF, FINGERTIP_BELOW_TCP, TARGET_REGION, ButtonPress, CubePush,
                        DrawerOpen, LightSwitch)

__all__ = ["KinematicCell", "BatchState", "CellFidelity"]

_DT = 0.05
_FINGER_SPEED = 0.008  # m per control step, about the twin's finger drive
_GRASP_TOLERANCE = 0.004
_GRASP_REACH = 0.01  # m off the TCP across the fingers and along them a closing grasp still takes (contacts)


def _down_poses(position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.zeros((len(position), 4, 4))
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1], m[:, 2, 2], m[:, 3, 3] = c, s, s, -c, -1.0, 1.0
    m[:, :3, 3] = position
    return m


@dataclass
class BatchState:
    """What the env needs of N cells after a step (arrays, one row per cell)."""

    tcp_pose: np.ndarray
    grasp_pose: np.ndarray
    goal_position: np.ndarray
    obstacle_pose: np.ndarray | None
    d_ro: np.ndarray
    d_gt: np.ndarray
    d_gp: np.ndarray
    stage: np.ndarray
    success: np.ndarray
    collided: np.ndarray
    step: np.ndarray
    q: np.ndarray


class KinematicCell:
    """N kinematic cells of one task; ``reset(rows, seeds)`` and ``step(rows, tcp_goals, gripper_open)``."""

    def __init__(self, task: str, n: int, obstacle: str | None = "plate", motion: str = "1d",
                 distance_noise: float = 0.0, robot_vertices: int | None = None, obstacle_vertices: int = 9,
                 fidelity: CellFidelity = CellFidelity()) -> None:
        self.fidelity = fidelity
        self.task, self.n, self.motion = task, n, motion
        self.grasp_task = task in GRASP_TASKS
        self.obstacle = obstacle
        self.half = np.asarray(OBSTACLE_SHAPES[obstacle]) / 2 if obstacle else None
        self.noise = distance_noise
        self.obstacle_vertices = obstacle_vertices
        self.key_points = distance.robot_key_points(distance.robot_vertices(motion, robot_vertices))
        z = np.zeros
        self.q = np.tile(zu3.HOME_Q, (n, 1))
        self.tcp_z = np.full(n, zu3.HOME_TCP[2])
        self.pending, self.carrying = np.tile(zu3.HOME_Q, (n, 1)), z(n, bool)  # a carried joint move (speed_limit)
        self.finger = np.full(n, zu3.FINGER_TRAVEL)
        self.close_from = np.full(n, zu3.FINGER_TRAVEL)  # the fingers' opening when the close began (contacts)
        self.open_cmd = np.ones(n, bool)
        self.t, self.steps = z(n), z(n, int)
        self.start, self.vel, self.low, self.high = z((n, 3)), z((n, 3)), z((n, 3)), z((n, 3))
        self.target, self.yaw, self.goal = z((n, 3)), z(n), z((n, 3))
        self.half_height = np.full(n, CUBE_HALF)
        self.is_cube = np.ones(n, bool)
        self.held = z(n, bool)
        self.prev_x = z(n)  # TCP x before the step, for the push
        self.fallen = z(n, bool)
        self.offset = z((n, 3))
        self.value = z(n)  # drawer opening, switch tilt, button depression
        self.stage = np.full(n, Stage.APPROACHING)
        self.collided, self.success = z(n, bool), z(n, bool)
        self.collided_links: list[tuple[str, ...]] = [()] * n  # the links of each cell's first collision
        self.rng = np.random.default_rng(0)
        self._cache: BatchState | None = None
        if obstacle is not None:
            k = math.isqrt(obstacle_vertices)
            if k * k != obstacle_vertices:
                distance.obstacle_key_vertices(np.eye(4), np.ones(3), obstacle_vertices)  # raises the clear error
            s = np.linspace(-1, 1, k) if k > 1 else np.zeros(1)
            gx, gy = np.meshgrid(s * self.half[0], s * self.half[1], indexing="ij")
            self._grid = np.stack([gx.ravel(), gy.ravel(), np.full(k * k, self.half[2])], axis=1)

    # -- episodes -----------------------------------------------------------------------------
    def reset(self, rows: np.ndarray, seeds: np.ndarray) -> None:
        for i, seed in zip(np.flatnonzero(rows), seeds):
            rng = np.random.default_rng(int(seed))
            (x0, x1), (y0, y1) = TARGET_REGION
            xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            self._place(i, xy, rng)
            self._sample_motion(i, rng)
        self.q[rows] = zu3.HOME_Q
        self.tcp_z[rows], self.carrying[rows] = zu3.HOME_TCP[2], False
        self.prev_x[rows] = zu3.HOME_TCP[0]
        self.finger[rows] = self.close_from[rows] = zu3.FINGER_TRAVEL
        self.open_cmd[rows] = True
        self.t[rows], self.steps[rows] = 0.0, 0
        self.held[rows], self.collided[rows], self.success[rows], self.fallen[rows] = False, False, False, False
        for i in np.flatnonzero(rows):
            self.collided_links[i] = ()
        self.stage[rows] = Stage.APPROACHING

    def _place(self, i: int, xy: np.ndarray, rng: np.random.Generator) -> None:
        self.value[i] = 0.0
        if self.task == "pick_place":
            side = 1.0 if xy[1] >= 0 else -1.0
            self.goal[i] = [rng.uniform(0.22, 0.28), -side * rng.uniform(0.22, 0.30), 0.0]
            self.is_cube[i] = rng.integers(2) == 0
            self.yaw[i] = rng.uniform(-math.pi / 4, math.pi / 4)
            self.half_height[i] = CUBE_HALF if self.is_cube[i] else BICYL_HALF_HEIGHT
            self.target[i] = [xy[0], xy[1], self.half_height[i]]
            self.goal[i, 2] = self.half_height[i]
        elif self.task == "drawer_open":
            self.target[i] = [xy[0], xy[1], DrawerOpen.HANDLE_Z]
            self.goal[i] = self.target[i] - [DrawerOpen.OPEN_FOR_SUCCESS + 0.02, 0, 0]
        elif self.task == "light_switch":
            self.target[i] = [xy[0], xy[1], LightSwitch.PIVOT_Z]  # the pivot
            self.value[i] = -LightSwitch.STABLE
            self.goal[i] = self._knob(self.target[i][None], np.array([LightSwitch.STABLE]))[0]
        elif self.task == "button_press":
            self.target[i] = [xy[0], xy[1], ButtonPress.TOP_Z]
            self.goal[i] = self.target[i] + [0, 0, FINGERTIP_BELOW_TCP - ButtonPress.TRAVEL - 0.002]
        else:  # cube_push
            self.target[i] = [xy[0], xy[1], CubePush.HALF]
            self.goal[i] = CubePush.push_point(np.array([[xy[0] - CubePush.PUSH, xy[1], CubePush.HALF]]))[0]

    def _sample_motion(self, i: int, rng: np.random.Generator) -> None:
        """The twin's own draw (``twin.obstacle.sample_motion``), so a seed gives both cells one world."""
        m = sample_motion(self.motion, rng, self.obstacle)
        self.start[i], self.vel[i], self.low[i], self.high[i] = m.start, m.velocity, m.low, m.high

    # -- geometry of the fixtures -------------------------------------------------------------
    @staticmethod
    def _knob(pivot: np.ndarray, tilt: np.ndarray) -> np.ndarray:
        r = LightSwitch.LEVER_LEN - 0.008
        return pivot + np.stack([r * np.sin(tilt), np.zeros_like(tilt), r * np.cos(tilt)], axis=-1)

    def _goal_centre(self) -> np.ndarray:
        """Where cube_push's cube must end: ``goal`` holds the far face's push point there."""
        return self.goal - CubePush.push_point(np.zeros(3))

    def _cube_side(self) -> np.ndarray:
        """``CubePush.side`` of every cell: -1 where the cube is more than PAST beyond its goal."""
        return np.where(self.target[:, 0] < self._goal_centre()[:, 0] - CubePush.PAST, -1.0, 1.0)

    def goal_position(self) -> np.ndarray:
        if self.task == "cube_push":
            back = CubePush.push_point(self._goal_centre(), -1.0)
            return np.where(self._cube_side()[:, None] > 0, self.goal, back)
        return self.goal

    def grasp_position(self) -> np.ndarray:
        if self.task == "drawer_open":
            return self.target - np.stack([self.value, 0 * self.value, 0 * self.value], axis=-1)
        if self.task == "light_switch":
            return self._knob(self.target, self.value)
        if self.task == "button_press":
            return self.target + np.array([0, 0, FINGERTIP_BELOW_TCP])
        if self.task == "cube_push":
            return CubePush.push_point(self.target, self._cube_side())
        return self.target

    def grasp_yaw(self) -> np.ndarray:
        if self.task != "pick_place":
            return np.zeros(self.n)
        yaw = self.yaw + np.where(self.is_cube, 0.0, math.pi / 2)
        return (yaw + math.pi / 2) % math.pi - math.pi / 2

    # -- one control step ---------------------------------------------------------------------
    def step(self, rows: np.ndarray, tcp_goal: np.ndarray, gripper_open: np.ndarray) -> None:
        """Advance the cells in ``rows`` (a boolean mask) by one control period."""
        idx = np.flatnonzero(rows)
        if len(idx) == 0:
            return
        q_before, finger_before, z_before = self.q[idx], self.finger[idx].copy(), self.tcp_z[idx].copy()
        q, ok = ik_nearest_batch(tcp_to_flange(tcp_goal[idx]), q_before)
        q = np.where(ok[:, None], np.clip(q, zu3.LOWER, zu3.UPPER), q_before)
        self.q[idx] = self._speed_limited(idx, q, ok) if self.fidelity.speed_limit else q
        starts = self.open_cmd[idx] & ~gripper_open[idx]
        self.close_from[idx[starts]] = self.finger[idx[starts]]
        self.open_cmd[idx] = gripper_open[idx]
        target_finger = np.where(gripper_open[idx], zu3.FINGER_TRAVEL, 0.0)
        self.finger[idx] += np.clip(target_finger - self.finger[idx], -_FINGER_SPEED, _FINGER_SPEED)
        self.t[idx] += _DT
        self.steps[idx] += 1
        frames = fk_frames(self.q[idx])
        tcp = frames[:, 5].copy()
        tcp[:, :3, 3] += tcp[:, :3, 2] * zu3.TCP_OFFSET
        self.tcp_z[idx] = tcp[:, 2, 3]
        if self.fidelity.contacts:
            self._contacts(idx, frames, z_before)
        self._update_task(idx, tcp, finger_before)
        self.prev_x[idx] = tcp[:, 0, 3]
        if self.obstacle is not None:
            hit = self._box_hits(idx, frames, self.finger[idx], self.t[idx])
            # The way there too (``collision_checks`` > 1): a link can cross the 3 mm plate between two step ends.
            checks = self.fidelity.collision_checks
            for k in range(1, checks):
                s = k / checks
                hit |= self._box_hits(idx, fk_frames(q_before + (self.q[idx] - q_before) * s),
                                      finger_before + (self.finger[idx] - finger_before) * s, self.t[idx] - _DT * (1 - s))
            names = collision_boxes()[0]
            for j in np.flatnonzero(hit.any(axis=0) & ~self.collided[idx]):
                self.collided_links[idx[j]] = tuple(sorted({names[b] for b in np.flatnonzero(hit[:, j])}))
            self.collided[idx] |= hit.any(axis=0)

    def _speed_limited(self, idx: np.ndarray, q: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """The twin's joint motion (``planning.control.JointMotion`` at the rated speeds), vectorised: each joint at
        most ``MAX_JOINT_STEP`` per step, and a move that needs more (another IK branch) carried through in joint
        space before new goals are taken, except near the table (TCP below ``RL_FLOOR``). The arm has no lag here,
        so the measured joints and the last command are one."""
        q_now = self.q[idx]
        high = self.tcp_z[idx] >= RL_FLOOR
        carrying = self.carrying[idx] & high
        target = np.where(carrying[:, None], self.pending[idx], q)
        starts = ~carrying & ok & high & np.any(np.abs(q - q_now) > MAX_JOINT_STEP, axis=1)
        self.pending[idx[starts]] = q[starts]
        limited = limit_joint_step(target, q_now, MAX_JOINT_STEP)
        self.carrying[idx] = (carrying | starts) & ~np.all(limited == self.pending[idx], axis=1)
        return limited

    def _contacts(self, idx: np.ndarray, frames: np.ndarray, z_before: np.ndarray) -> None:
        """cube_push: fingers that come down onto the cube's top (their tips above it before the step, inside its box
        after) knock it over: in the twin they land on it and PhysX tips or shoots it off (traced in pure PPO's and
        SAC's twin episodes), a push that can no longer succeed. Without this the cell slides the cube out from under
        them, and the push goes on as if the fingers had come from behind."""
        if self.task != "cube_push":
            return
        above = z_before - FINGERTIP_BELOW_TCP >= 2 * CubePush.HALF - 1e-3
        if not above.any():
            return
        names, _, halves = collision_boxes()
        fingers = [b for b, name in enumerate(names) if name.startswith("finger")]
        boxes = box_poses(frames, self.finger[idx])[fingers].reshape(len(fingers) * len(idx), 4, 4)
        cube = np.tile(np.eye(4), (len(idx), 1, 1))
        cube[:, :3, 3] = self.target[idx]
        hit = distance.box_box_overlap(boxes, np.repeat(halves[fingers], len(idx), axis=0),
                                       np.tile(cube, (len(fingers), 1, 1)), np.full((len(boxes), 3), CubePush.HALF))
        self.fallen[idx[above & hit.reshape(len(fingers), len(idx)).any(axis=0)]] = True

    def _update_task(self, idx: np.ndarray, tcp: np.ndarray, finger_before: np.ndarray) -> None:
        p = tcp[:, :3, 3]
        grasp = self.grasp_position()[idx]
        d_gt = np.linalg.norm(p - grasp, axis=1)
        closing = ~self.open_cmd[idx]
        if self.grasp_task:
            width = {"pick_place": np.where(self.is_cube[idx], CUBE_HALF, 0.010), "drawer_open": 0.0075,
                     "light_switch": 0.006}[self.task]
            if self.fidelity.contacts and self.task == "pick_place":
                # The part between the fingers as they close past its width, as the twin's fingers take whatever
                # they sweep: it was inside their opening when the close began, and it is within _GRASP_REACH along
                # and across them; shut beforehand they meet its top instead. Not for the handle and the lever: in
                # the twin shut fingers hook the one and push the other, and with this rule the cell gave the PPO
                # files that do so 2.5% and 20.5% where the twin gives 60.5% and 92.0%.
                rel = np.einsum("nji,nj->ni", tcp[:, :3, :3], grasp - p)  # in the TCP's frame, x along the travel
                at_part = (finger_before > width + 1e-3) & (np.abs(rel[:, 0]) + width < self.close_from[idx]) & \
                    np.all(np.abs(rel[:, 1:]) < _GRASP_REACH, axis=1)
            else:
                at_part = d_gt < _GRASP_TOLERANCE
            grabbed = closing & (self.finger[idx] <= width + 1e-3) & (at_part | self.held[idx])
            newly = grabbed & ~self.held[idx]
            self.offset[idx[newly]] = self.target[idx[newly]] - p[newly]
            self.held[idx] = grabbed
        if self.task == "pick_place":
            h = idx[self.held[idx]]
            self.target[h] = tcp[self.held[idx], :3, 3] + self.offset[h]
            dropped = idx[~self.held[idx]]
            # A part let go of more than 1.5 cm above the table falls over, as the bicylinder does in the
            # twin: it can no longer be placed.
            self.fallen[dropped] |= self.target[dropped, 2] > self.half_height[dropped] + 0.015
            self.target[dropped, 2] = self.half_height[dropped]
            xy = np.linalg.norm(self.target[idx, :2] - self.goal[idx, :2], axis=1)
            self.success[idx] = (xy < 0.03) & (self.target[idx, 2] < self.half_height[idx] + 0.01) & ~self.fallen[idx]
            manipulated = self.held[idx]
        elif self.task == "drawer_open":
            pulled = np.clip(self.target[idx, 0] - p[:, 0], 0.0, DrawerOpen.TRAVEL)
            self.value[idx] = np.where(self.held[idx], np.maximum(self.value[idx], pulled), self.value[idx])
            self.success[idx] = self.value[idx] >= DrawerOpen.OPEN_FOR_SUCCESS
            manipulated = self.held[idx]
        elif self.task == "light_switch":
            rel = p - self.target[idx]
            tilt = np.clip(np.arctan2(rel[:, 0], rel[:, 2]), -0.7, 0.7)
            rest = np.where(self.value[idx] >= 0, LightSwitch.STABLE, -LightSwitch.STABLE)
            self.value[idx] = np.where(self.held[idx], tilt, rest)
            self.success[idx] = self.value[idx] > math.radians(15)
            manipulated = self.held[idx]
        elif self.task == "button_press":
            over = np.linalg.norm(p[:, :2] - self.target[idx, :2], axis=1) < 0.02
            depth = np.clip(self.target[idx, 2] + FINGERTIP_BELOW_TCP - p[:, 2], 0.0, ButtonPress.TRAVEL)
            self.value[idx] = np.where(over, depth, 0.0)
            manipulated = over & (p[:, 2] - FINGERTIP_BELOW_TCP <= self.target[idx, 2] + 1e-3)
            self.success[idx] = self.value[idx] >= ButtonPress.PRESS_FOR_SUCCESS
        else:  # cube_push: the closed fingers (2 cm thick along x) push the cube's far face or its near one
            c = self.target[idx]
            # Across the face: the fingers (1.1 cm either side of the TCP) touching it at all, or with contacts their
            # centre on it; a finger's edge on the cube's corner turns it in the twin rather than pushing it on.
            reach = CubePush.HALF + (0.0 if self.fidelity.contacts else 0.011)
            band = (np.abs(p[:, 1] - c[:, 1]) < reach) & (p[:, 2] - FINGERTIP_BELOW_TCP < 2 * CubePush.HALF)
            face = p[:, 0] - 0.01 - CubePush.HALF
            near_face = p[:, 0] + 0.01 + CubePush.HALF
            # Beside the face before this step (a 3.7 cm step can sweep past its centre in one go).
            behind = band & (self.prev_x[idx] > c[:, 0]) & (face <= c[:, 0] + 1e-3)
            before = band & (self.prev_x[idx] < c[:, 0]) & (near_face >= c[:, 0] - 1e-3)
            touching = behind | before
            self.target[idx, 0] = np.where(behind, np.minimum(c[:, 0], face),
                                           np.where(before, np.maximum(c[:, 0], near_face), c[:, 0]))
            self.success[idx] = (np.linalg.norm(self.target[idx, :2] - self._goal_centre()[idx, :2], axis=1) < 0.02) \
                & ~self.fallen[idx]
            manipulated = touching
        d_gt = np.linalg.norm(p - self.grasp_position()[idx], axis=1)
        self.stage[idx] = next_stage(self.stage[idx], d_gt < 0.003, manipulated, d_gt, self.grasp_task)

    def _obstacle_poses(self, idx: np.ndarray, t: np.ndarray | None = None) -> np.ndarray:
        pose = np.tile(np.eye(4), (len(idx), 1, 1))
        pose[:, :3, 3] = rail_position(self.start[idx], self.vel[idx], self.low[idx], self.high[idx],
                                       (self.t[idx] if t is None else t)[:, None])
        return pose

    def _box_hits(self, idx: np.ndarray, frames: np.ndarray, finger: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(boxes, cells): which robot link boxes (the arm in ``frames``, fingers opened by ``finger``) intersect the
        obstacle box at time ``t``, all cells and boxes in one test."""
        poses = box_poses(frames, finger)
        k = len(poses)
        poses = poses.reshape(k * len(idx), 4, 4)
        halves = np.repeat(collision_boxes()[2], len(idx), axis=0)
        obstacle = np.tile(self._obstacle_poses(idx, t), (k, 1, 1))
        hit = distance.box_box_overlap(poses, halves, obstacle, np.tile(self.half, (len(poses), 1)))
        return hit.reshape(k, len(idx))

    # -- what the env sees ------------------------------------------------------------------
    def observe(self, rows: np.ndarray | None = None) -> BatchState:
        """The state of every cell, recomputed only for ``rows`` (a boolean mask; all when None): the
        geometry loop often steps a few cells of many."""
        idx = np.arange(self.n) if rows is None or self._cache is None else np.flatnonzero(rows)
        if self._cache is None:
            n = self.n
            self._cache = BatchState(
                tcp_pose=np.zeros((n, 4, 4)), grasp_pose=np.zeros((n, 4, 4)), goal_position=np.zeros((n, 3)),
                obstacle_pose=np.zeros((n, 4, 4)) if self.obstacle is not None else None, d_ro=np.zeros(n),
                d_gt=np.zeros(n), d_gp=np.zeros(n), stage=np.zeros(n, int), success=np.zeros(n, bool),
                collided=np.zeros(n, bool), step=np.zeros(n, int), q=np.zeros((n, 6)))
        c = self._cache
        if len(idx):
            frames = fk_frames(self.q[idx])
            tcp = frames[:, 5].copy()
            tcp[:, :3, 3] += tcp[:, :3, 2] * zu3.TCP_OFFSET
            grasp = _down_poses(self.grasp_position()[idx], self.grasp_yaw()[idx])
            if self.obstacle is not None:
                links = link_frames(frames, self.finger[idx])
                pts = np.stack([links[l][:, :3, :3] @ np.asarray(p) + links[l][:, :3, 3] for l, p in self.key_points],
                               axis=1)
                obstacle = self._obstacle_poses(idx)
                opts = obstacle[:, None, :3, 3] + self._grid[None]
                diff = pts[:, :, None] - opts[:, None]
                d_ro = np.sqrt(np.einsum("nijk,nijk->nij", diff, diff).min(axis=(1, 2)))
                if self.noise > 0:
                    d_ro = np.maximum(0.0, d_ro + self.rng.normal(0.0, self.noise, len(idx)))
                c.obstacle_pose[idx] = obstacle
            else:
                d_ro = np.full(len(idx), np.inf)
            p = tcp[:, :3, 3]
            goal = self.goal_position()[idx]
            c.tcp_pose[idx], c.grasp_pose[idx], c.goal_position[idx] = tcp, grasp, goal
            c.d_ro[idx], c.d_gt[idx] = d_ro, np.linalg.norm(p - grasp[:, :3, 3], axis=1)
            c.d_gp[idx] = np.linalg.norm(p - goal, axis=1)
            c.stage[idx], c.success[idx], c.collided[idx] = self.stage[idx], self.success[idx], self.collided[idx]
            c.step[idx], c.q[idx] = self.steps[idx], self.q[idx]
        return BatchState(**{k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(c).items()})
