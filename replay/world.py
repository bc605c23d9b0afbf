"""A world from a log: for any logged episode, simulated or real, the world the twin can re-simulate.

- The obstacle follows its logged path. Where the log has the plant's truth (a simulated session), the path is
  the true centre at every control step, linear between them. Otherwise (a real cell) it is perception's fits:
  each axis a cubic smoothing spline through the sightings, its smoothing chosen by generalised
  cross-validation (``scipy.interpolate.make_smoothing_spline``), sampled every control period. The plate rides
  level on its rail, so only its centre is taken. Past the log's end the plate goes on along its rail at its
  last measured velocity (``twin.obstacle.LoggedPath``); a re-run reports how long it ran past the log.
- The task's target starts at its logged pose (truth, else perception's first sighting), and the fixture around
  it is laid out there (``twin.tasks.TaskFixture.locate``); the job (pick_place's place area) is the layout seed's.
- The arm starts at the first logged robot state's joints.

An episode whose world cannot be rebuilt (an unknown task, an obstacle never seen, no target, no robot state)
raises ``WorldNotRebuilt`` naming the episode and the reason; a batch goes on with the others.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from capture.cores.convert import from_matrix
from planning.zu3 import CONTROL_PERIOD
from replay.logged import LoggedSession, MalformedMessage
from twin.obstacle import LoggedPath, rail_bounds
from twincell.errors import TwincellError
from twincell.spec import TASK_NAMES

__all__ = ["LoggedWorld", "WorldNotRebuilt", "world_of", "worlds_of", "SMOOTHING"]

SMOOTHING = ("a cubic smoothing spline per axis through perception's sightings, smoothing by generalised "
             "cross-validation (scipy make_smoothing_spline), sampled every 50 ms")
MIN_SIGHTINGS = 5  # fewer obstacle sightings than this in an episode: its path is not known


class WorldNotRebuilt(TwincellError):
    """A logged episode's world cannot be rebuilt; the message names the episode and why."""

    def __init__(self, path: str, episode: int, reason: str) -> None:
        self.episode, self.reason = episode, reason
        super().__init__(f"{path}: episode {episode}: its world cannot be rebuilt: {reason}")


@dataclass(frozen=True)
class LoggedWorld:
    """One logged episode's world, as the plant re-simulates it (``PlantCore.start_episode(world=...)``)."""

    episode: int
    task: str
    layout_seed: int            # the seed the cell's job is laid out from (a real world's: 0, as its twin had)
    real: bool                  # the log's world was a real cell's (no seed)
    target_label: str
    target_pose: tuple[float, ...]  # 16, row-major: the target's start
    arm: tuple[float, ...]          # 6 joints (rad): the arm's start
    obstacle: LoggedPath | None
    source: str                 # where the obstacle's path came from: "truth" or "perception"
    sightings: int = 0          # the samples the path was made from
    notes: tuple[str, ...] = field(default=())

    @property
    def target_matrix(self) -> np.ndarray:
        return np.asarray(self.target_pose, float).reshape(4, 4)

    @property
    def method(self) -> str:
        if self.obstacle is None:
            return "no obstacle"
        return ("the plant's true centre every control step, linear between" if self.source == "truth"
                else SMOOTHING)

    def describe(self) -> dict:
        """For the re-run's start event and reports: where each part of the world came from."""
        return {"world": "logged", "episode": self.episode, "real": self.real, "obstacle_source": self.source,
                "obstacle_method": self.method, "obstacle_samples": self.sightings,
                "obstacle_logged_s": round(self.obstacle.end, 3) if self.obstacle is not None else None,
                "target_label": self.target_label, "notes": list(self.notes)}


def _episode_messages(log: LoggedSession, suffix: str, episode: int) -> list:
    out = []
    for logged in log.ordered(suffix):
        try:
            message = logged.message
        except MalformedMessage:
            continue
        if message.header.episode == episode:
            out.append(message)
    return out


def _sightings(messages: list, label: str, kind: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(times, 4x4 poses) of ``label``'s detections, one per message, in stamp order; a repeated stamp once."""
    times, poses = [], []
    for m in sorted(messages, key=lambda m: m.header.stamp):
        for d in m.detections:
            if d.label == label and (kind is None or d.kind == kind):
                if not times or m.header.stamp > times[-1]:
                    times.append(float(m.header.stamp))
                    poses.append(from_matrix(d.pose))
                break
    return np.asarray(times, float), np.asarray(poses, float).reshape(-1, 4, 4)


def _smoothed_path(times: np.ndarray, centres: np.ndarray, period: float, low, high) -> LoggedPath:
    """Perception's sightings as a path: a GCV smoothing spline per moving axis, sampled every ``period``."""
    from scipy.interpolate import make_smoothing_spline

    grid = np.arange(times[0], times[-1] + 1e-9, period)
    if len(grid) < 2:
        grid = np.array([times[0], times[-1]])
    out = np.empty((len(grid), 3))
    for k in range(3):
        if high[k] <= low[k] or np.ptp(centres[:, k]) == 0:
            out[:, k] = np.median(centres[:, k]) if high[k] > low[k] else low[k]
            continue
        out[:, k] = make_smoothing_spline(times, centres[:, k])(grid)
    out = np.clip(out, low, high)
    return LoggedPath(tuple(map(float, grid)), tuple(map(tuple, out.tolist())), tuple(low), tuple(high))


def _layout_label(task: str, seed: int) -> str:
    """The target's label the twin tracks when the log does not say (a real cell's: its layout seed's, as the
    live twin had it; pick_place's target depends on the seed)."""
    from twin.cell import Cell, CellConfig

    probe = Cell(CellConfig(task=task, obstacle=None))
    probe.reset(seed)
    return probe.task.target_label


def world_of(log: LoggedSession, episode: int, period: float = CONTROL_PERIOD) -> LoggedWorld:
    """The world of ``episode`` of ``log``; ``WorldNotRebuilt`` when it cannot be had."""
    path = str(log.path)
    s = log.settings
    start = log.starts.get(episode)
    if start is None:
        raise WorldNotRebuilt(path, episode, "its start event is not in the log")
    task = start.task or s.task
    if task not in TASK_NAMES:
        raise WorldNotRebuilt(path, episode, f"unknown task {task!r} (this twincell knows {', '.join(TASK_NAMES)})")
    world = json.loads(start.world_json or "{}")
    real = bool(start.real_world) or log.world == "real"
    robots = _episode_messages(log, "robot/state", episode)
    if not robots:
        raise WorldNotRebuilt(path, episode, "no robot state: the arm's start is not known")
    arm = tuple(map(float, min(robots, key=lambda r: r.step).joint_positions))
    truth = _episode_messages(log, "plant/truth", episode)
    detections = _episode_messages(log, "perception/detections", episode)
    obstacles = _episode_messages(log, "perception/obstacle", episode)
    label = world.get("target_label") or _layout_label(task, 0 if real else int(start.seed))
    notes: list[str] = []
    source = "truth" if truth else "perception"
    target_from = truth or detections
    t_times, t_poses = _sightings(target_from, label, None)
    if not len(t_times):
        raise WorldNotRebuilt(path, episode, f"the target {label!r} is never seen")
    obstacle = None
    samples = 0
    if s.obstacle:
        low, high = rail_bounds(s.motion)
        if truth:
            o_times, o_poses = _sightings(truth, s.obstacle, "obstacle")
        else:
            merged = obstacles + detections
            o_times, o_poses = _sightings(merged, s.obstacle, "obstacle")
        samples = len(o_times)
        if samples < (2 if truth else MIN_SIGHTINGS):
            raise WorldNotRebuilt(path, episode, f"the obstacle {s.obstacle!r} is seen {samples} time(s): too few "
                                  f"for its path (at least {2 if truth else MIN_SIGHTINGS})")
        centres = o_poses[:, :3, 3]
        if truth:
            obstacle = LoggedPath(tuple(map(float, o_times)), tuple(map(tuple, centres.tolist())), low, high)
        else:
            obstacle = _smoothed_path(o_times, centres, period, low, high)
        if o_times[0] > period + 1e-9:
            notes.append(f"the obstacle is first seen {o_times[0]:.2f} s in; before that it is held there")
    layout_seed = 0 if real else int(start.seed)
    return LoggedWorld(episode=episode, task=task, layout_seed=layout_seed, real=real, target_label=label,
                       target_pose=tuple(map(float, t_poses[0].reshape(-1))), arm=arm, obstacle=obstacle,
                       source=source, sightings=samples, notes=tuple(notes))


def worlds_of(log: LoggedSession) -> tuple[list[LoggedWorld], list[WorldNotRebuilt]]:
    """Every episode's world that can be rebuilt, and the reasons for those that cannot."""
    worlds, errors = [], []
    for episode in sorted(log.starts):
        try:
            worlds.append(world_of(log, episode))
        except WorldNotRebuilt as error:
            errors.append(error)
    return worlds, errors
