"""The twin core: a second SAPIEN cell that knows the cell's layout (the job: fixture bases, the place
area, as a real twin knows them from CAD) and takes everything that moves from its inputs: the arm
from the robot state, the target and the obstacle from the detections (perception's, or the plant's
true poses with ``--ground-truth``) of the episode's own frames. Never from the plant's own state. A real
world has no seed: its fixture (the drawer's cabinet, the switch's and the button's bases, the push's
start) is laid out where its target is first seen, at rest. It computes D_ro, D_gt, D_gp and the stage,
and says how old its view is. The obstacle's last sighting is carried forward to the robot
state's time at the velocity of its last two sightings (perception lags a frame or two behind the
arm: at 10 cm/s that is more than a centimetre). A grabbed part that the fingers hide moves with the gripper,
as a twin attaches what its robot holds; a touched one they hide is where they prove it (a button
pressed is below the fingertips); with the gripper at the part, a perceived pose that jumps is a
view of the part behind the fingers, not a move, and is not taken.

Its scene for viewers is stamped on the session clock: the robot state's cell time plus the episode's
start there, from the start event.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from capture.cores.convert import Output, Sequencer, from_matrix, header, matrix, session_ns, set_pose, stamp
from capture.messages import Detections, EpisodeEvent, RobotState, SceneUpdate, TwinState, topic_key
from planning.kinematics import tcp_pose
from twin.cell import Cell, CellConfig
from twin.obstacle import obstacle_half_extents
from twincell import numerics
from twincell.errors import ConfigError

__all__ = ["TwinConfig", "TwinCore", "RestingFrame", "DETECTION_SOURCES"]

DETECTION_SOURCES = {"perception": "perception/detections", "truth": "plant/truth"}
MAX_PREDICTION = 0.25  # s: the longest the twin carries an obstacle sighting forward
NEAR_TARGET = 0.04     # m from the TCP within which the fingers hide the target from the camera
TARGET_JUMP = 0.01     # m a perceived target may move between frames while the gripper is at it


@dataclass(frozen=True)
class TwinConfig:
    cell: str = "cell0"
    task: str = "pick_place"
    obstacle: str | None = "plate"
    motion: str = "1d"
    distance_noise: float = 0.005  # D_n, m
    source: str = "perception"     # or "truth" (--ground-truth)
    predict: bool = True           # carry the obstacle forward from its last sighting at its measured velocity

    def __post_init__(self) -> None:
        if self.source not in DETECTION_SOURCES:
            raise ConfigError(f"twin source must be one of {sorted(DETECTION_SOURCES)}, got {self.source!r}")

    @property
    def detections_topic(self) -> str:
        return DETECTION_SOURCES[self.source]


@dataclass
class RestingFrame:
    """Which camera frame a robot state's twin state rests on: the one ``lag`` frames before the newest
    the plant has taken in this episode (0: none yet; the twin goes on with the newest it has). One
    rule for the live twin node and replay's in-process loop; make a new one each episode."""

    lag: int
    first: int = 0
    newest: int = 0

    def wanted(self, camera_sequence: int) -> int:
        """The frame for a robot state that names ``camera_sequence`` (0: it took none)."""
        if camera_sequence:
            self.newest = camera_sequence
            self.first = self.first or camera_sequence
        return self.newest - self.lag if self.newest and self.newest - self.lag >= self.first else 0


class TwinCore:
    def __init__(self, config: TwinConfig = TwinConfig()) -> None:
        numerics.warn_if_inactive()
        self.config = config
        self.cell = Cell(CellConfig(task=config.task, obstacle=config.obstacle, motion=config.motion,
                                    distance_noise=config.distance_noise, exact_distance=False))
        self.seq = Sequencer()
        self.episode = -1
        self._target: np.ndarray | None = None
        self._obstacle: np.ndarray | None = None
        self._obstacle_seen: np.ndarray | None = None
        self._obstacle_seen_at: float | None = None
        self._obstacle_velocity = np.zeros(3)
        self._target_label = ""
        self._start_ns = 0  # the episode's start on the session clock
        self._located = True

    def key(self, suffix: str) -> str:
        return topic_key(self.config.cell, suffix)

    def start_episode(self, event: EpisodeEvent, episode: int) -> None:
        """Lay the cell out for the episode's job; nothing that moves is known until it is seen."""
        world = json.loads(event.world_json or "{}")
        if world.get("task", self.config.task) != self.config.task:
            raise ConfigError(f"episode is for task {world.get('task')!r}, this twin models {self.config.task!r}")
        self.episode = episode
        self._start_ns = session_ns(event.session_start)
        self.cell.reset(int(event.seed))
        self._located = not event.real_world  # a real world's fixture is laid out where its target is first seen
        self._target_label = world.get("target_label") or self.cell.task.target_label
        self._target = self._obstacle = self._obstacle_seen = None
        self._obstacle_seen_at: float | None = None
        self._obstacle_velocity = np.zeros(3)
        self._held: np.ndarray | None = None  # the target's pose in the TCP frame while grabbed
        self._seen_at: float | None = None

    def update(self, robot: tuple[RobotState, int], detections: tuple[Detections, int] | None,
               obstacle: tuple[Detections, int] | None = None) -> list[Output]:
        """The twin state for one robot state, with the newest detections (or none yet) and, where the
        obstacle comes ahead of them (``perception/obstacle``, a newer frame's), its sighting: then the
        obstacle is taken from that and the targets and the halt from ``detections``."""
        return [o for part in self.update_stages(robot, detections, obstacle) for o in part]

    def update_stages(self, robot: tuple[RobotState, int], detections: tuple[Detections, int] | None,
                      obstacle: tuple[Detections, int] | None = None) -> Iterator[list[Output]]:
        """``update`` in two parts: the twin state, which the planner waits for, then the scene for
        viewers. Run it to the end: the scene's sequence numbers count on it."""
        (r, r_seq) = robot
        t = r.header.stamp
        # Sightings from another episode show another world (a real cell's last one, before its parts were reset).
        if detections is not None and detections[0].header.episode != self.episode:
            detections = None
        if obstacle is not None and obstacle[0].header.episode != self.episode:
            obstacle = None
        inputs = [(self.key("robot/state"), r_seq)]
        target_seen = obstacle_seen = halt = False
        halt_reason = ""
        q = np.asarray(r.joint_positions, float)
        tcp = tcp_pose(q)
        carried = self._held is not None and not r.gripper_open
        if detections is not None:
            d, d_seq = detections
            inputs.append((self.key(self.config.detections_topic), d_seq))
            for det in sorted(d.detections, key=lambda x: -x.score):
                if det.label == self._target_label and not target_seen:
                    target_seen = True
                    pose = from_matrix(det.pose)
                    if self._believe(pose, tcp, carried):
                        if not self._located:
                            self.cell.locate(pose)
                            self._located = True
                        self._target = pose
                elif obstacle is None and not obstacle_seen:
                    obstacle_seen = self._sight_obstacle(det, d.header.stamp)
            self._seen_at = d.header.stamp
            halt, halt_reason = d.halt, d.halt_reason
        if obstacle is not None:
            o, o_seq = obstacle
            inputs.append((self.key("perception/obstacle"), o_seq))
            for det in sorted(o.detections, key=lambda x: -x.score):
                if not obstacle_seen:
                    obstacle_seen = self._sight_obstacle(det, o.header.stamp)
            self._seen_at = max(self._seen_at if self._seen_at is not None else -np.inf, o.header.stamp)
        if carried and (self.config.source != "truth" or not target_seen):
            # The part in the gripper is hidden by the fingers: it moves with the gripper.
            self._target = tcp @ self._held
        elif not target_seen and self._target is not None:
            # A touched part the fingers hide is where they prove it is (a pressed button is below them).
            proved = self.cell.task.touched_pose(tcp, self._target)
            self._target = proved if proved is not None else self._target
        if self._obstacle_seen is not None:
            # Where the obstacle is now: the last sighting carried forward at its measured velocity.
            ahead = min(max(t - self._obstacle_seen_at, 0.0), MAX_PREDICTION) if self.config.predict else 0.0
            self._obstacle = self._obstacle_seen.copy()
            self._obstacle[:3, 3] += self._obstacle_velocity * ahead
        s = self.cell.sync(q, r.gripper_width, r.gripper_open, self._obstacle, self._target)
        self._held = np.linalg.inv(tcp) @ s.target_pose if (self.cell.task.grasp and s.manipulated) else None
        n = self.seq.next("twin/state")
        msg = TwinState(
            header=header(n, t, self.episode, inputs), step=r.step, tcp_pose=matrix(s.tcp_pose),
            target_pose=matrix(s.target_pose), grasp_pose=matrix(s.grasp_pose), goal_position=s.goal_position.tolist(),
            has_obstacle=s.obstacle_pose is not None and self._obstacle is not None,
            obstacle_pose=matrix(s.obstacle_pose if s.obstacle_pose is not None else np.eye(4)),
            d_ro=s.d_ro if self._obstacle is not None else float("inf"), d_gt=s.d_gt, d_gp=s.d_gp, stage=s.stage,
            target_seen=self._target is not None, obstacle_seen=obstacle_seen,
            perception_age=t - self._seen_at if self._seen_at is not None else float("inf"), task_done=s.success,
            halt=halt, halt_reason=halt_reason)
        yield [Output("twin/state", msg, n)]
        yield [Output("twin/scene", self._scene(s, t), self.seq.next("twin/scene"))]

    def _sight_obstacle(self, det, at: float) -> bool:
        """Take one detection as a sighting of the cell's obstacle, if it is one and not older than the
        last (whose velocity it then gives)."""
        if det.kind != "obstacle" or det.label != self.config.obstacle:
            return False
        if self._obstacle_seen_at is not None and at < self._obstacle_seen_at:
            return False
        pose = from_matrix(det.pose)
        if self._obstacle_seen_at is not None and at > self._obstacle_seen_at:
            dt = at - self._obstacle_seen_at
            self._obstacle_velocity = (pose[:3, 3] - self._obstacle_seen[:3, 3]) / dt if dt <= MAX_PREDICTION else np.zeros(3)
        self._obstacle_seen, self._obstacle_seen_at = pose, at
        return True

    def _believe(self, pose: np.ndarray, tcp: np.ndarray, carried: bool) -> bool:
        """Whether to take a perceived target pose. True poses always; a perceived one neither while the
        part is in the gripper (what shows between the fingers is not the part's pose) nor when, with
        the gripper at the part, it jumps by more than ``TARGET_JUMP`` (the fingers hide most of it)."""
        if self.config.source == "truth":
            return True
        if carried:
            return False
        if self._target is not None and np.linalg.norm(tcp[:3, 3] - self._target[:3, 3]) < NEAR_TARGET:
            return bool(np.linalg.norm(pose[:3, 3] - self._target[:3, 3]) <= TARGET_JUMP)
        return True

    def _scene(self, s, t: float) -> SceneUpdate:
        """The twin's target and obstacle as boxes, for viewers."""
        scene = SceneUpdate()
        items = [("target", s.target_pose, np.array([0.015, 0.015, 0.015]), (0.9, 0.3, 0.2))]
        if self._obstacle is not None:
            items.append(("obstacle", s.obstacle_pose, obstacle_half_extents(self.config.obstacle), (0.2, 0.5, 0.9)))
        for name, pose, half, rgb in items:
            e = scene.entities.add()
            e.timestamp.CopyFrom(stamp(t, self._start_ns))
            e.frame_id, e.id = "world", f"twin/{name}"
            cube = e.cubes.add()
            set_pose(cube.pose, pose)
            cube.size.x, cube.size.y, cube.size.z = (float(2 * h) for h in half)
            cube.color.r, cube.color.g, cube.color.b, cube.color.a = (*rgb, 0.6)
        return scene
