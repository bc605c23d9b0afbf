"""The plant core: the physical stand-in. A SAPIEN cell of its own executes robot commands, moves the
obstacle, judges each episode (success, collision, overtime) and takes the camera's frames.

A function of (config, episode seeds, ordered commands): the plant executes, in each 50 ms control
period, the command that answered its last robot state, or holds the last target when none came in time
(the robot state says which). Replay re-simulates a plant from the logged episode starts and the
commands its robot states name, and must get the same states.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from capture.cores.convert import (Output, Sequencer, calibration, color_image, depth_image, detections_message,
                                   header, transforms)
from capture.messages import EpisodeEvent, EpisodeOutcome, RobotCommand, RobotState, topic_key
from planning import zu3
from twin.cell import Cell, CellConfig, CellState
from twincell.errors import ConfigError

__all__ = ["PlantConfig", "PlantCore", "camera_tick", "validate_command"]


@dataclass(frozen=True)
class PlantConfig:
    """``camera``: render the camera at ``camera_hz`` (640×480 by default, with D435i-like depth noise);
    off, the plant is physics only (replay's re-simulation). The plant's ``tf`` is what a robot driver
    publishes (its links from the encoders, the calibrated camera); the true poses of the target and the
    obstacle go on ``plant/truth`` only, for the twin with ``--ground-truth`` and for comparison."""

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

    def __post_init__(self) -> None:
        if not 0 < self.camera_hz <= 20:
            raise ConfigError(f"camera_hz must be in (0, 20] (the control rate caps it), got {self.camera_hz}")
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be at least 1, got {self.max_steps}")

    def cell_config(self) -> CellConfig:
        return CellConfig(task=self.task, obstacle=self.obstacle, motion=self.motion, render=self.camera,
                          width=self.width, height=self.height, exact_distance=False)


def camera_tick(step: int, camera_hz: float, control_hz: float = 20.0) -> bool:
    """Whether the camera takes a frame at the end of control period ``step`` (12 Hz over 20 Hz: steps
    0, 2, 4, 5, 7, …)."""
    ratio = camera_hz / control_hz
    return step == 0 or math.floor(step * ratio + 1e-9) > math.floor((step - 1) * ratio + 1e-9)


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
        self.outcome = EpisodeOutcome.EPISODE_OUTCOME_UNSPECIFIED

    def key(self, suffix: str) -> str:
        return topic_key(self.config.cell, suffix)

    def start_episode(self, episode: int, seed: int, last: bool = False) -> list[Output]:
        """Reset the cell for an episode: the start event (with the world), then the first robot state."""
        self.episode, self.done, self._last = episode, False, last
        self.state = self.cell.reset(seed)
        self._q_target, self._gripper_open = self.state.qpos.copy(), True
        self.outcome = EpisodeOutcome.EPISODE_OUTCOME_UNSPECIFIED
        if self.config.camera:
            from capture.perception.camera import DepthNoise, SapienCameraSource

            noise = DepthNoise() if self.config.depth_noise else None
            self._camera = SapienCameraSource(self.cell, noise=noise, seed=seed + 7919)
        world = {"task": self.config.task, "seed": int(seed), "obstacle": self.config.obstacle,
                 "motion": self.config.motion, "max_steps": self.config.max_steps,
                 "obstacle_motion": _jsonable(asdict(self.cell.motion)) if self.cell.motion is not None else None,
                 "target_pose": self.state.target_pose.tolist(), "goal_position": self.state.goal_position.tolist(),
                 "target_label": self.cell.task.target_label}
        n = self.seq.next("episode")
        event = EpisodeEvent(header=header(n, self.state.time, episode), start=True, task=self.config.task, seed=seed,
                             world_json=json.dumps(world, sort_keys=True))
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
        final = s.success or s.collided or s.step >= self.config.max_steps
        out = self._observe(executed, final)
        if final:
            self.done = True
            self.outcome = (EpisodeOutcome.EPISODE_OUTCOME_SUCCESS if s.success else
                            EpisodeOutcome.EPISODE_OUTCOME_COLLISION if s.collided else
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

    def _observe(self, executed: int | None, final: bool = False) -> list[Output]:
        s, ep, t = self.state, self.episode, self.state.time
        out = []
        frame = self._camera.read() if self._camera is not None and camera_tick(s.step, self.config.camera_hz) else None
        camera_seq = self.seq.counts.get("camera/color", 0) + 1 if frame is not None else 0
        n = self.seq.next("robot/state")
        inputs = [(self.key("robot/command"), executed)] if executed is not None else []
        out.append(Output("robot/state", RobotState(
            header=header(n, t, ep, inputs), step=s.step, joint_positions=s.qpos.tolist(),
            gripper_width=s.gripper_width, gripper_open=self._gripper_open, executed_command=executed is not None,
            camera_sequence=camera_seq, final=final), n))
        if frame is not None:
            h, w = frame.depth.shape
            out.append(Output("camera/color", color_image(frame.color, t), self.seq.next("camera/color")))
            out.append(Output("camera/depth", depth_image(frame.depth, t), self.seq.next("camera/depth")))
            out.append(Output("camera/calibration", calibration(frame.intrinsics, w, h, t),
                              self.seq.next("camera/calibration")))
            self._camera_pose = frame.camera_pose
        poses = dict(self.cell.link_poses())
        if self._camera_pose is not None:
            poses["camera"] = self._camera_pose
        out.append(Output("tf", transforms(poses, t), self.seq.next("tf")))
        out.append(self._truth(n))
        return out

    def _truth(self, robot_seq: int) -> Output:
        """The true poses as detections: what a perfect perception would say."""
        from capture.perception.core import Detection, PerceptionResult

        s = self.state
        found = [Detection(self.cell.task.target_label, s.target_pose, 1.0, 0, "target")]
        if s.obstacle_pose is not None:
            found.append(Detection(self.config.obstacle, s.obstacle_pose, 1.0, 0, "obstacle"))
        n = self.seq.next("plant/truth")
        hdr = header(n, s.time, self.episode, [(self.key("robot/state"), robot_seq)])
        return Output("plant/truth", detections_message(PerceptionResult(found, []), hdr, 0, ground_truth=True), n)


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
