"""The plant core: the physical stand-in. A SAPIEN cell of its own executes robot commands, moves the
obstacle, judges each episode (success, collision, overtime) and takes the camera's frames.

A function of (config, episode seeds, ordered commands): the plant executes, in each 50 ms control
period, the command that answered its last robot state, or holds the last target when none came in time
(the robot state says which). Replay re-simulates a plant from the logged episode starts and the
commands its robot states name, and must get the same states.

It owns the session clock (``capture.cores.convert.session_clock``): each episode starts one control
period after the cell time at which the one before ended, whatever the wall clock did in between (a
realtime session's pauses included). Its Foxglove messages are stamped on it; its start events say where.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from capture.cores.convert import (Output, Sequencer, calibration, color_image, depth_image, detections_message,
                                   header, session_clock, session_ns, transforms)
from capture.messages import EpisodeEvent, EpisodeOutcome, RobotCommand, RobotState, topic_key
from planning import zu3
from twin.cell import Cell, CellConfig, CellState, camera_pose
from twin.foreign import FOREIGN_KINDS, add_foreign_object, place_foreign
from twincell import numerics
from twincell.errors import ConfigError

__all__ = ["PlantConfig", "PlantCore", "camera_tick", "validate_command", "foreign_place"]

FOREIGN_AWAY = (10.0, 10.0, 1.0)  # where the foreign object is while out of the cell (beyond the camera's range)


@dataclass(frozen=True)
class PlantConfig:
    """``camera``: the plant has the camera, at ``camera_hz`` (640×480 by default, with D435i-like depth
    noise); without it (``--ground-truth`` sessions) the plant is physics only. The plant's ``tf`` is what a robot driver
    publishes (its links from the encoders, the calibrated camera); the true poses of the target and the
    obstacle go on ``plant/truth`` only, for the twin with ``--ground-truth`` and for comparison.
    ``render`` off, a camera's frames are counted but not taken: replay re-simulates a plant so, and its
    robot states and tf come out as live (they name the frames and carry the camera's fixed pose).
    ``foreign``: an object no model knows (a kind of ``twin.foreign.FOREIGN_KINDS``) stands
    in the workspace, at a place drawn from the episode's seed, during control steps
    [``foreign_steps[0]``, ``foreign_steps[1]``), and far out of the cell otherwise; the arm touching it
    is a collision."""

    cell: str = "cell0"
    task: str = "pick_place"
    obstacle: str | None = "plate"
    motion: str = "1d"
    max_steps: int = 1500
    camera: bool = True
    camera_hz: float = 12.0
    width: int = 640
    height: int = 480
    depth_noise: bool = True
    render: bool = True
    foreign: str | None = None
    foreign_steps: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        if not 0 < self.camera_hz <= 20:
            raise ConfigError(f"camera_hz must be in (0, 20] (the control rate caps it), got {self.camera_hz}")
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be at least 1, got {self.max_steps}")
        if self.foreign is not None:
            if self.foreign not in FOREIGN_KINDS:
                raise ConfigError(f"foreign object kind must be one of {', '.join(FOREIGN_KINDS)}, "
                                  f"got {self.foreign!r}")
            a, b = self.foreign_steps
            if not 0 <= a < b:
                raise ConfigError(f"foreign_steps must be control steps A < B (A >= 0), "
                                  f"got {tuple(self.foreign_steps)}")

    def cell_config(self) -> CellConfig:
        return CellConfig(task=self.task, obstacle=self.obstacle, motion=self.motion, render=self.camera and self.render,
                          width=self.width, height=self.height, exact_distance=False)


def camera_tick(step: int, camera_hz: float, control_hz: float = 20.0) -> bool:
    """Whether the camera takes a frame at the end of control period ``step`` (12 Hz over 20 Hz: steps
    0, 2, 4, 5, 7, …)."""
    ratio = camera_hz / control_hz
    return step == 0 or math.floor(step * ratio + 1e-9) > math.floor((step - 1) * ratio + 1e-9)


def foreign_place(seed: int, target_xy, goal_xy) -> np.ndarray:
    """Where an episode's foreign object stands (x, y): drawn from the seed, 10 cm or more from the target
    and off the camera's view of it, and clear of the arm's path (home to target, target to goal)."""
    from planning.kinematics import tcp_pose

    home = tcp_pose(zu3.HOME_Q)[:2, 3]
    target, goal = np.asarray(target_xy, float)[:2], np.asarray(goal_xy, float)[:2]
    return place_foreign(np.random.default_rng([int(seed), 4242]), target, keep_clear=((home, target), (target, goal)))


def validate_command(command: RobotCommand, step: int) -> str | None:
    """Why a command cannot be executed at ``step``, or None."""
    if command.for_step != step:
        return f"command answers step {command.for_step}, the robot is at step {step}"
    q = np.asarray(command.joint_targets, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        return f"command needs 6 finite joint targets, got {list(command.joint_targets)}"
    return None


class PlantCore:
    def __init__(self, config: PlantConfig) -> None:
        numerics.warn_if_inactive()
        self.config = config
        self.cell = Cell(config.cell_config())
        self.seq = Sequencer()
        self.episode = -1
        self.state: CellState | None = None
        self.done = True
        self._camera = None
        self._gripper_open = True
        self._q_target = zu3.HOME_Q.copy()
        self._last = False
        self._camera_pose: np.ndarray | None = None
        self._foreign = None  # (entity, its pose in the workspace) while an episode has one
        self.outcome = EpisodeOutcome.EPISODE_OUTCOME_UNSPECIFIED
        self.start_ns = 0  # where the current episode starts on the session clock

    @property
    def session_start(self) -> float:
        """s on the session clock at which the current episode's cell time is 0."""
        return self.start_ns / 1e9

    def key(self, suffix: str) -> str:
        return topic_key(self.config.cell, suffix)

    def start_episode(self, episode: int, seed: int, last: bool = False,
                      session_start: float | None = None, world=None) -> list[Output]:
        """Reset the cell for an episode: the start event (with the world), then the first robot state.
        The episode starts on the session clock one control period after the last one ended (the first at
        0 s); ``session_start`` (s) places it elsewhere, for a re-run that cannot run the episodes before
        it (a log that lacks them). ``world``: a logged episode's (``replay.world.LoggedWorld``), laid out on
        the seed's job: its target's start, its obstacle's path, its arm's start; its start event says where
        they came from, and a real one's says ``real_world`` as the live one did (the twin lays the fixture out
        where it first sees the target)."""
        if session_start is not None:
            self.start_ns = session_ns(session_start)
        elif self.state is not None:
            self.start_ns = session_clock(self.start_ns, self.state.time)
        self.episode, self.done, self._last = episode, False, last
        self.state = self.cell.reset(seed)
        if world is not None:
            self.state = self.cell.enter_world(world.target_matrix, world.obstacle, np.asarray(world.arm, float))
        self._q_target, self._gripper_open = self.state.qpos.copy(), True
        self.outcome = EpisodeOutcome.EPISODE_OUTCOME_UNSPECIFIED
        if self.config.camera and self.config.render:
            from capture.perception.camera import DepthNoise, SapienCameraSource

            noise = DepthNoise() if self.config.depth_noise else None
            self._camera = SapienCameraSource(self.cell, noise=noise, seed=seed + 7919)
        world_record = {"task": self.config.task, "seed": int(seed), "obstacle": self.config.obstacle,
                 "motion": self.config.motion, "max_steps": self.config.max_steps,
                 "obstacle_motion": (_jsonable(asdict(self.cell.motion)) if self.cell.motion is not None and world is None
                                     else None),
                 "target_pose": self.state.target_pose.tolist(), "goal_position": self.state.goal_position.tolist(),
                 "target_label": self.cell.task.target_label}
        if world is not None:
            world_record["logged"] = world.describe()
        self._foreign = None
        if self.config.foreign is not None:
            xy = foreign_place(seed, self.state.target_pose[:2, 3], self.state.goal_position)
            entity = add_foreign_object(self.cell, self.config.foreign, xy, collision=True)
            self._foreign = (entity, entity.pose)
            world_record["foreign"] = {"kind": self.config.foreign, "position": [float(v) for v in entity.pose.p],
                                "steps": [int(v) for v in self.config.foreign_steps]}
            self._place_foreign(self.state.step)
        n = self.seq.next("episode")
        event = EpisodeEvent(header=header(n, self.state.time, episode), start=True, task=self.config.task, seed=seed,
                             world_json=json.dumps(world_record, sort_keys=True), session_start=self.session_start,
                             real_world=world is not None and world.real)
        return [Output("episode", event, n), *self._observe(executed=None)]

    def step(self, command: RobotCommand | None, command_sequence: int = 0) -> list[Output]:
        """One control period: execute ``command`` (it must answer the current step) or hold."""
        if self.done:
            raise ConfigError("the episode is over; start_episode() first")
        executed = None
        if command is not None and validate_command(command, self.state.step) is None:
            self._q_target = np.clip(np.asarray(command.joint_targets, float), zu3.LOWER, zu3.UPPER)
            self._gripper_open = bool(command.gripper_open)
            executed = command_sequence
        self.state = s = self.cell.step(self._q_target, self._gripper_open)
        collided = s.collided or self._touches_foreign()
        self._place_foreign(s.step)
        final = s.success or collided or s.step >= self.config.max_steps
        out = self._observe(executed, final)
        if final:
            self.done = True
            self.outcome = (EpisodeOutcome.EPISODE_OUTCOME_SUCCESS if s.success else
                            EpisodeOutcome.EPISODE_OUTCOME_COLLISION if collided else
                            EpisodeOutcome.EPISODE_OUTCOME_OVERTIME)
            out.append(self.end_event(self.outcome))
        return out

    def end_event(self, outcome: int) -> Output:
        """The episode's end (also used by the node to abort an episode)."""
        self.done = True
        n = self.seq.next("episode")
        s = self.state
        event = EpisodeEvent(header=header(n, s.time, self.episode), start=False, task=self.config.task,
                             seed=self.cell.seed, outcome=outcome, steps=s.step, duration=s.time, last=self._last)
        return Output("episode", event, n)

    def foreign_present(self, step: int) -> bool:
        """Whether the episode's foreign object is in the workspace at control step ``step``."""
        a, b = self.config.foreign_steps
        return self._foreign is not None and a <= step < b

    def _place_foreign(self, step: int) -> None:
        """Put the foreign object where it is at ``step``: in the workspace, or far out of the cell."""
        import sapien

        if self._foreign is not None:
            entity, pose = self._foreign
            entity.set_pose(pose if self.foreign_present(step) else sapien.Pose(list(FOREIGN_AWAY)))

    def _touches_foreign(self) -> bool:
        """Whether a link of the arm touches the foreign object in the control period just run."""
        if not self.foreign_present(self.state.step - 1):
            return False
        fid = self._foreign[0].per_scene_id
        robot = {link.entity.per_scene_id for link in self.cell.robot.links}
        for contact in self.cell.scene.get_contacts():
            a, b = contact.bodies[0].entity.per_scene_id, contact.bodies[1].entity.per_scene_id
            if (a == fid and b in robot) or (b == fid and a in robot):
                if any(p.separation <= 0.0 for p in contact.points):
                    return True
        return False

    def _observe(self, executed: int | None, final: bool = False) -> list[Output]:
        s, ep, t = self.state, self.episode, self.state.time
        out = []
        tick = self.config.camera and camera_tick(s.step, self.config.camera_hz)
        frame = self._camera.read() if tick and self._camera is not None else None
        camera_seq = self.seq.counts.get("camera/color", 0) + 1 if tick else 0
        n = self.seq.next("robot/state")
        inputs = [(self.key("robot/command"), executed)] if executed is not None else []
        out.append(Output("robot/state", RobotState(
            header=header(n, t, ep, inputs), step=s.step, joint_positions=s.qpos.tolist(),
            gripper_width=s.gripper_width, gripper_open=self._gripper_open, executed_command=executed is not None,
            camera_sequence=camera_seq, final=final), n))
        if tick:
            self._camera_pose = frame.camera_pose if frame is not None else camera_pose()
        poses = dict(self.cell.link_poses())
        if self._camera_pose is not None:
            poses["camera"] = self._camera_pose
        # The small messages first: perception has the frame's tf and calibration when its images arrive.
        out.append(Output("tf", transforms(poses, t, start_ns=self.start_ns), self.seq.next("tf")))
        out.append(self._truth(n))
        if frame is not None:
            h, w = frame.depth.shape
            at = self.start_ns
            camera = [("camera/calibration", calibration(frame.intrinsics, w, h, t, at)),
                      ("camera/color", color_image(frame.color, t, at)), ("camera/depth", depth_image(frame.depth, t, at))]
            out.extend(Output(suffix, msg, self.seq.next(suffix)) for suffix, msg in camera)
        elif tick:  # counted, not taken (replay)
            for suffix in ("camera/color", "camera/depth", "camera/calibration"):
                self.seq.next(suffix)
        return out

    def _truth(self, robot_seq: int) -> Output:
        """The true poses as detections: what a perfect perception would say."""
        from capture.perception.core import Detection, PerceptionResult

        s = self.state
        found = [Detection(self.cell.task.target_label, s.target_pose, 1.0, 0, "target")]
        if s.obstacle_pose is not None:
            found.append(Detection(self.config.obstacle, s.obstacle_pose, 1.0, 0, "obstacle"))
        unknown = []
        if self.foreign_present(s.step):
            from capture.perception.core import UnknownObject

            size = np.broadcast_to(np.asarray(FOREIGN_KINDS[self.config.foreign][1], float), (3,))
            unknown.append(UnknownObject(np.asarray(self._foreign[1].p, float), 2 * size, 0, None, 0.0))
        n = self.seq.next("plant/truth")
        hdr = header(n, s.time, self.episode, [(self.key("robot/state"), robot_seq)])
        msg = detections_message(PerceptionResult(found, unknown), hdr, 0, ground_truth=True)
        if unknown:  # what a perfect perception would say: halt
            msg.halt, msg.halt_reason = True, f"{len(unknown)} unknown object(s) in the workspace"
        return Output("plant/truth", msg, n)


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value
