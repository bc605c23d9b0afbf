"""``twincell view``: a log becomes a rerun recording, laid out for the cell.

Examples::

    twincell view session.mcap                          # writes session.rrd beside it
    twincell view session.mcap -o /tmp/s.rrd --spawn    # and opens it in the rerun viewer
    twincell view session.mcap --json                   # {"output", "messages", "entities", "seconds", "damage"}
    rerun /tmp/s.rrd                                    # look at it later, on a machine with a display

Timelines (every entity is on all three):

- ``cell_time``: seconds of simulated cell time, from each message's ``header.stamp`` (Foxglove messages:
  their own timestamps). The cell's clock restarts at 0 with every episode, so episode k is shifted to
  start where episode k-1 ended: one monotonic session time, the one ``twincell explain --at`` counts
  in, in which a single episode's log reads exactly its stamps.
- ``step``: episode × 10 000 + control step (episode 2, step 37 → 20037), from the robot state the
  message rests on: step through a replay one control period at a time and still see which episode.
- ``wall_time``: when the recorder received the message (MCAP log time): live latency and stalls.

Entities: ``world/robot/<link>`` (the tf's link poses with each link's collision boxes),
``world/camera`` (pose from tf, pinhole from the calibration; ``color`` as JPEG, ``depth`` as 16-bit
millimetres), ``world/truth/<label>`` (plant/truth, green) against ``world/perceived/<label>``
(perception, orange; ``unknown`` in red), ``world/twin/…`` (the twin's scene boxes, TCP, grasp pose and
place position, blue), ``plots/…`` (D_ro against D_T, reward, the twin's distances, joints), ``states/…``
(episode, planner mode, stage, gripper, safety as state lanes) and ``events/…`` (text logs: episodes,
safety, planner, perception, robot, nodes).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from capture.logfile import Damage, LogFormatError, LogMessage, LogReader
from capture.messages import EpisodeOutcome, PlannerMode, split_key
from replay.explain import switch_name
from twincell.errors import ConfigError

__all__ = ["ViewReport", "convert", "cell_blueprint", "open_viewer", "cmd_view", "TIMELINES", "STEP_BASE"]

TIMELINES = ("cell_time", "step", "wall_time")
STEP_BASE = 10_000          # step timeline: episode * STEP_BASE + control step (episodes last at most 1500 steps)
DISTANCE_CAP = 1.0          # m: D_ro is infinite (10 in the planner) while no obstacle is seen; plots stop here
AGE_CAP = 1.0               # s: the twin's perception age is infinite before its first detections
JPEG_QUALITY = 90
TARGET_HALF = 0.015         # m: half size of the box drawn for a target or fixture (as the twin's scene)

_TRUTH = (60, 200, 90)
_PERCEIVED = (255, 150, 30)
_UNKNOWN = (230, 40, 40)
_TWIN = (70, 130, 255)
_MODES = {PlannerMode.PLANNER_MODE_GEOMETRY: "geometry", PlannerMode.PLANNER_MODE_RL: "rl",
          PlannerMode.PLANNER_MODE_HALT: "halt"}
_STAGES = {1: "approaching", 2: "manipulating", 3: "executing"}
_OUTCOME_LEVEL = {"success": "INFO", "collision": "ERROR", "overtime": "WARN", "aborted": "WARN"}
# A Foxglove message has no header: it belongs to the episode of the last header from the node that sent it.
_SIBLING = {"camera/color": "robot/state", "camera/depth": "robot/state", "camera/calibration": "robot/state",
            "tf": "robot/state", "twin/scene": "twin/state", "perception/poses": "perception/detections"}


def _rr():
    """rerun, imported where it is used (``twincell --help`` must not pay for it)."""
    try:
        import rerun
    except ImportError as exc:  # pragma: no cover - rerun-sdk is a declared dependency
        from twincell.errors import DependencyNotInstalled

        raise DependencyNotInstalled("twincell view needs rerun: pip install rerun-sdk==0.41.0") from exc
    return rerun


@dataclass
class ViewReport:
    """What a conversion wrote: the .rrd, how many log messages it read, the entities it made, the
    time it took, and where the log was damaged (empty when it was intact)."""

    output: str
    messages: int = 0
    entities: list[str] = field(default_factory=list)
    seconds: float = 0.0
    damage: list[Damage] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"output": self.output, "messages": self.messages, "entities": self.entities,
                "seconds": round(self.seconds, 3),
                "damage": [{"offset": d.offset, "reason": d.reason} for d in self.damage]}


# ---------------------------------------------------------------------------------------------- layout

def cell_blueprint():
    """The layout: the 3D cell with D_ro against D_T under it on the left; the camera's colour (with
    the true and perceived boxes projected into it) and depth, the state lanes, the plots and the event
    log on the right; the time panel on the session's cell time."""
    import rerun.blueprint as rrb

    left = rrb.Vertical(
        rrb.Spatial3DView(name="cell", origin="world", line_grid=rrb.LineGrid3D(visible=True, spacing=0.1)),
        rrb.TimeSeriesView(name="D_ro against D_T (m)", origin="plots/distance"),
        row_shares=[3, 1])
    camera = rrb.Horizontal(
        rrb.Spatial2DView(name="colour", origin="world/camera",
                          contents=["$origin/color", "/world/truth/**", "/world/perceived/**"]),
        rrb.Spatial2DView(name="depth", origin="world/camera", contents=["$origin/depth"]))
    plots = rrb.Tabs(
        rrb.TimeSeriesView(name="reward", origin="plots/reward"),
        rrb.TimeSeriesView(name="twin", origin="plots/twin"),
        rrb.TimeSeriesView(name="joints (rad)", origin="plots/joints"),
        rrb.TimeSeriesView(name="gripper (m)", origin="plots/gripper"))
    right = rrb.Vertical(
        camera,
        rrb.StateTimelineView(name="episode, mode, stage, gripper, safety", origin="states"),
        plots,
        rrb.TextLogView(name="events", origin="events"),
        row_shares=[2.2, 1.2, 1.3, 1.3])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]),
                         rrb.TimePanel(timeline="cell_time"))


# ---------------------------------------------------------------------------------------------- clock

class _Clock:
    """Places each message on the three timelines. Keeps, per episode, its offset on the session's
    cell time and the robot step of each stamp, so that messages without a step land on the step of
    the sensor data they rest on."""

    def __init__(self) -> None:
        self.offsets: dict[int, float] = {}
        self.latest: dict[int, float] = {}
        self.steps: dict[tuple[int, int], int] = {}
        self.last_step: dict[int, int] = {}
        self.by_suffix: dict[str, int] = {}
        self.episode = 0
        self.now: tuple[int, float] = (0, 0.0)

    def offset(self, episode: int) -> float:
        if episode not in self.offsets:
            ends = [self.offsets[e] + self.latest.get(e, 0.0) for e in self.offsets]
            self.offsets[episode] = max(ends) if ends else 0.0
        return self.offsets[episode]

    def episode_of(self, suffix: str) -> int:
        return self.by_suffix.get(_SIBLING.get(suffix, ""), self.episode)

    def saw_header(self, suffix: str, episode: int) -> None:
        self.by_suffix[suffix] = self.episode = episode

    def note_step(self, episode: int, stamp: float, step: int) -> None:
        self.steps[(episode, _key(stamp))] = step
        self.last_step[episode] = step

    def place(self, episode: int, stamp: float, step: int | None = None) -> tuple[float, int]:
        """(session cell time, step timeline value) of a message of ``episode`` at ``stamp``."""
        offset = self.offset(episode)
        if math.isfinite(stamp):
            self.latest[episode] = max(self.latest.get(episode, 0.0), stamp)
        else:
            stamp = self.latest.get(episode, 0.0)
        if step is None:
            step = self.steps.get((episode, _key(stamp)), self.last_step.get(episode, 0))
        self.now = (episode, stamp)
        return offset + stamp, episode * STEP_BASE + int(step)


def _key(stamp: float) -> int:
    return int(round(stamp * 1e6))


def _stamp(ts) -> float:
    return ts.seconds + ts.nanos * 1e-9


def _cap(x: float, cap: float) -> float:
    """A distance or age for plotting: infinities and anything past ``cap`` drawn at ``cap``."""
    return cap if not math.isfinite(x) or x > cap else (-cap if x < -cap else float(x))


def _path_part(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name) or "_"


def _matrix(values) -> np.ndarray | None:
    return np.asarray(values, dtype=float).reshape(4, 4) if len(values) == 16 else None


def _outcome_name(outcome: int) -> str:
    try:
        return EpisodeOutcome.Name(outcome).removeprefix("EPISODE_OUTCOME_").lower()
    except ValueError:
        return f"outcome {outcome}"


# ---------------------------------------------------------------------------------------------- converter

class _Converter:
    """Turns decoded log messages into rerun data on one recording stream. Every handler takes the
    message and its placement; bad content becomes a warning in ``events/``, never an exception."""

    def __init__(self, rec) -> None:
        self.rr = _rr()
        self.rec = rec
        self.clock = _Clock()
        self.entities: set[str] = set()
        self.links_drawn: set[str] = set()
        self.frames_drawn: set[str] = set()
        self.pinhole: tuple | None = None
        self.shown: dict[str, set[str]] = {"truth": set(), "perceived": set()}
        self.unknown_shown = False
        self.states: dict[str, str] = {}
        self.mode: dict[int, str] = {}
        self.reachable = True
        self.twin_axes = False
        self.ended: set[int] = set()
        self.handlers = {
            "robot/state": self.robot_state, "tf": self.tf, "camera/calibration": self.calibration,
            "camera/color": self.color, "camera/depth": self.depth, "plant/truth": self.detections,
            "perception/detections": self.detections, "twin/state": self.twin_state, "twin/scene": self.twin_scene,
            "planner/decision": self.decision, "episode": self.episode, "safety": self.safety,
        }

    # -- plumbing
    def log(self, path: str, *archetypes, static: bool = False) -> None:
        self.entities.add(path)
        self.rec.log(path, *archetypes, static=static)

    def text(self, path: str, text: str, level: str = "INFO") -> None:
        self.log(f"events/{path}", self.rr.TextLog(text, level=level))

    def state(self, lane: str, value: str) -> None:
        """A state lane changes only when its value does (an empty value is a gap). A message of an
        episode that has ended (the twin's answer to the final robot state comes after the end event)
        does not reopen its lanes."""
        if value and self.clock.now[0] in self.ended:
            return
        if self.states.get(lane) != value:
            self.states[lane] = value
            self.log(f"states/{lane}", self.rr.StateChange(state=value))

    def transform(self, path: str, m: np.ndarray) -> None:
        self.log(path, self.rr.Transform3D(translation=m[:3, 3], mat3x3=m[:3, :3]))

    def static_setup(self) -> None:
        rr = self.rr
        self.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        from twin.tasks import TARGET_REGION

        (x0, x1), (y0, y1) = TARGET_REGION
        self.log("world/cell/target_region", rr.LineStrips3D(
            [[[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]]], colors=[(150, 150, 150)],
            labels=["target region"]), static=True)
        series = {
            "plots/distance/d_ro": ("D_ro", (230, 80, 40), 2.0),
            "plots/distance/d_t": ("switch distance (D_T, less in the task zone)", (120, 120, 120), 1.5),
            "plots/reward": ("reward", (60, 160, 60), 1.5), "plots/twin/d_gt": ("D_gt (m)", (70, 130, 255), 1.5),
            "plots/twin/d_gp": ("D_gp (m)", (160, 90, 220), 1.5),
            "plots/twin/perception_age": ("perception age (s)", (150, 150, 150), 1.0),
            "plots/gripper/width": ("gripper width", (70, 130, 255), 1.5),
        }
        for path, (name, color, width) in series.items():
            self.log(path, rr.SeriesLines(names=name, colors=[color], widths=width), static=True)
        self.log("plots/joints", rr.SeriesLines(names=[f"j{i}" for i in range(1, 7)]), static=True)
        lanes = {
            "mode": (["geometry", "rl", "halt"], [(70, 130, 255), (255, 150, 30), (230, 40, 40)]),
            "stage": (list(_STAGES.values()), [(120, 190, 250), (250, 200, 80), (110, 200, 120)]),
            "gripper": (["open", "closed"], [(200, 200, 200), (90, 90, 90)]),
            "safety": (["clear", "halt"], [(110, 200, 120), (230, 40, 40)]),
        }
        for lane, (values, colors) in lanes.items():
            self.log(f"states/{lane}", rr.StateConfiguration(values=values, colors=colors), static=True)

    # -- one message
    def add(self, m: LogMessage, msg: Any) -> None:
        try:
            _, suffix = split_key(m.topic)
        except ConfigError:
            return                      # not a twincell topic: nothing to draw
        head = suffix.split("/", 1)[0]
        handler = self.handlers.get(suffix) or (self.stats if head == "stats" else None)
        if handler is None:
            return                      # robot/command, perception/poses: shown through what they caused
        self.rec.set_time("wall_time", timestamp=np.datetime64(int(m.log_time), "ns"))
        if msg is None:
            self._place_now()
            self.text("log", f"malformed message on {m.topic} (sequence {m.sequence}): it does not parse", "WARN")
            return
        if head == "stats":             # a node's closing stats: their header carries no time; now it is
            self._place_now()
        elif "header" in msg.DESCRIPTOR.fields_by_name:
            episode, stamp = int(msg.header.episode), float(msg.header.stamp)
            self.clock.saw_header(suffix, episode)
            step = _own_step(suffix, msg)
            if suffix == "robot/state":
                self.clock.note_step(episode, stamp, step)
            self._set(*self.clock.place(episode, stamp, step))
        else:
            self._set(*self.clock.place(self.clock.episode_of(suffix), _foxglove_stamp(suffix, msg)))
        handler(msg)

    def _set(self, cell_time: float, step: int) -> None:
        self.rec.set_time("cell_time", duration=cell_time)
        self.rec.set_time("step", sequence=step)

    def _place_now(self) -> None:
        episode, stamp = self.clock.now
        self._set(*self.clock.place(episode, stamp))

    # -- handlers
    def robot_state(self, msg) -> None:
        rr = self.rr
        if len(msg.joint_positions):
            self.log("plots/joints", rr.Scalars(np.asarray(msg.joint_positions, float)))
        self.log("plots/gripper/width", rr.Scalars(float(msg.gripper_width)))
        self.state("gripper", "open" if msg.gripper_open else "closed")
        if msg.step > 0 and not msg.executed_command:
            self.text("robot", f"step {msg.step}: no command came in time; the robot held its last target", "WARN")

    def tf(self, msg) -> None:
        from twin.robot import LINK_PARTS

        rr = self.rr
        for t in msg.transforms:
            name = t.child_frame_id
            if name in LINK_PARTS:
                path = f"world/robot/{_path_part(name)}"
                if name not in self.links_drawn:
                    self.links_drawn.add(name)
                    self.log(path, _link_boxes(rr, name), static=True)
            elif name == "camera":
                path = "world/camera"
            else:
                path = f"world/frames/{_path_part(name)}"
                if name not in self.frames_drawn:
                    self.frames_drawn.add(name)
                    self.log(path, rr.TransformAxes3D(0.05), static=True)
            r, p = t.rotation, t.translation
            self.log(path, rr.Transform3D(translation=[p.x, p.y, p.z], quaternion=rr.Quaternion(xyzw=[r.x, r.y, r.z, r.w])))

    def calibration(self, msg) -> None:
        if len(msg.K) != 9 or msg.width <= 0 or msg.height <= 0:
            self.text("camera", f"calibration with {len(msg.K)} K values for {msg.width}x{msg.height}: not drawn", "WARN")
            return
        key = (tuple(msg.K), msg.width, msg.height)
        if key != self.pinhole:
            self.pinhole = key
            rr = self.rr
            self.log("world/camera", rr.Pinhole(image_from_camera=np.asarray(msg.K, float).reshape(3, 3),
                                                resolution=[msg.width, msg.height], camera_xyz=rr.ViewCoordinates.RDF,
                                                image_plane_distance=0.15))

    def color(self, msg) -> None:
        """JPEG: a 640×480 frame goes from 900 KB to about 30 KB, encoded in 2 ms by OpenCV (rerun's own
        ``Image.compress`` goes through PIL and takes 20 times longer for the same bytes)."""
        import cv2

        from capture.cores.convert import image_array

        try:
            pixels = image_array(msg)
        except ConfigError as exc:
            self.text("camera", f"colour frame not drawn: {exc}", "WARN")
            return
        if msg.encoding == "rgb8":
            pixels = pixels[..., ::-1]   # OpenCV encodes BGR
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(pixels), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            self.text("camera", "colour frame not drawn: JPEG encoding failed", "WARN")
            return
        self.log("world/camera/color", self.rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))

    def depth(self, msg) -> None:
        """16-bit millimetres, as a D435i delivers depth: half the bytes of float32 metres, and no loss
        that matters at the sensor's noise. Invalid pixels (NaN, ≤ 0, past 65 m) become 0, no return."""
        from capture.cores.convert import image_array

        if msg.encoding == "16UC1" and len(msg.data) == 2 * msg.width * msg.height:
            mm = np.frombuffer(msg.data, dtype="<u2").reshape(msg.height, msg.width)
        else:
            try:
                metres = image_array(msg)
            except ConfigError as exc:
                self.text("camera", f"depth frame not drawn: {exc}", "WARN")
                return
            if msg.encoding != "32FC1":
                self.text("camera", f"depth frame not drawn: encoding {msg.encoding!r} is not 32FC1 or 16UC1", "WARN")
                return
            with np.errstate(invalid="ignore"):
                mm = np.where(np.isfinite(metres) & (metres > 0) & (metres < 65.535), metres * 1000.0 + 0.5, 0)
            mm = mm.astype(np.uint16)
        self.log("world/camera/depth", self.rr.DepthImage(mm, meter=1000.0))

    def detections(self, msg) -> None:
        from twin.obstacle import OBSTACLE_SHAPES, obstacle_half_extents

        rr = self.rr
        source = "truth" if msg.ground_truth else "perceived"
        color = _TRUTH if msg.ground_truth else _PERCEIVED
        seen: set[str] = set()
        for det in msg.detections:
            pose = _matrix(det.pose.m)
            if pose is None or det.label in seen:
                continue
            seen.add(det.label)
            half = obstacle_half_extents(det.label) if det.label in OBSTACLE_SHAPES else np.full(3, TARGET_HALF)
            label = det.label if msg.ground_truth else f"{det.label} {det.score:.2f}"
            path = f"world/{source}/{_path_part(det.label)}"
            self.transform(path, pose)
            self.log(path, rr.Boxes3D(half_sizes=[half], colors=[color], labels=[label], fill_mode="majorwireframe"))
        for label in self.shown[source] - seen:
            self.log(f"world/{source}/{_path_part(label)}", rr.Clear(recursive=False))
        self.shown[source] = seen
        if not msg.ground_truth:
            if msg.unknown:
                self.unknown_shown = True
                self.log("world/perceived/unknown", rr.Boxes3D(
                    centers=[list(u.centroid)[:3] for u in msg.unknown],
                    half_sizes=[np.asarray(list(u.extent)[:3] or [0.01] * 3) / 2 for u in msg.unknown],
                    colors=[_UNKNOWN], labels=[f"unknown ({u.best_label} {u.best_score:.2f})" for u in msg.unknown]))
            elif self.unknown_shown:
                self.unknown_shown = False
                self.log("world/perceived/unknown", rr.Clear(recursive=False))
            if msg.reason:
                self.text("perception", f"camera frame {msg.camera_sequence}: {msg.reason}", "WARN")

    def twin_state(self, msg) -> None:
        rr = self.rr
        if not self.twin_axes:
            self.twin_axes = True
            self.log("world/twin/tcp", rr.TransformAxes3D(0.05), static=True)
            self.log("world/twin/grasp", rr.TransformAxes3D(0.03), static=True)
        for name, values in (("tcp", msg.tcp_pose.m), ("grasp", msg.grasp_pose.m)):
            m = _matrix(values)
            if m is not None:
                self.transform(f"world/twin/{name}", m)
        if len(msg.goal_position) == 3:
            self.log("world/twin/goal", rr.Points3D([list(msg.goal_position)], radii=0.01, colors=[_TWIN],
                                                    labels=["place"]))
        self.log("plots/twin/d_gt", rr.Scalars(_cap(msg.d_gt, DISTANCE_CAP)))
        self.log("plots/twin/d_gp", rr.Scalars(_cap(msg.d_gp, DISTANCE_CAP)))
        self.log("plots/twin/perception_age", rr.Scalars(_cap(msg.perception_age, AGE_CAP)))
        self.state("stage", _STAGES.get(msg.stage, f"stage {msg.stage}"))

    def twin_scene(self, msg) -> None:
        rr = self.rr
        for d in msg.deletions:
            if d.id:
                self.log(_scene_path(d.id), rr.Clear(recursive=True))
        for e in msg.entities:
            if not e.cubes:
                continue
            cubes = e.cubes
            self.log(_scene_path(e.id), rr.Boxes3D(
                centers=[[c.pose.position.x, c.pose.position.y, c.pose.position.z] for c in cubes],
                quaternions=[rr.Quaternion(xyzw=[c.pose.orientation.x, c.pose.orientation.y, c.pose.orientation.z,
                                                 c.pose.orientation.w]) for c in cubes],
                half_sizes=[[c.size.x / 2, c.size.y / 2, c.size.z / 2] for c in cubes],
                colors=[(*_TWIN, 110)], fill_mode="solid", labels=[e.id.rsplit("/", 1)[-1]] * len(cubes)))

    def decision(self, msg) -> None:
        rr = self.rr
        self.log("plots/distance/d_ro", rr.Scalars(_cap(msg.d_ro, DISTANCE_CAP)))
        self.log("plots/distance/d_t", rr.Scalars(_cap(msg.d_t, DISTANCE_CAP)))
        self.log("plots/reward", rr.Scalars(float(msg.reward)))
        episode = self.clock.now[0]
        mode = _MODES.get(msg.mode, "unspecified")
        before = self.mode.get(episode)
        if mode != before:
            self.mode[episode] = mode
            if mode == "halt":
                self.text("planner", f"step {msg.step}: halt: {msg.halt_reason or 'no reason given'}", "WARN")
            else:
                switch = switch_name(msg.task_zone)
                why = (f"D_ro {msg.d_ro:.3f} m > {switch} {msg.d_t:.3f} m" if mode == "geometry"
                       else f"D_ro {msg.d_ro:.3f} m <= {switch} {msg.d_t:.3f} m" if mode == "rl" else "")
                self.text("planner", f"step {msg.step}: {before or 'start'} -> {mode} ({why})".replace(" ()", ""),
                          "DEBUG" if before not in (None, "halt") else "INFO")
        self.state("mode", mode)
        if self.reachable and not msg.reachable:
            self.text("planner", f"step {msg.step}: no IK solution for the goal; the arm holds", "WARN")
        self.reachable = bool(msg.reachable)

    def episode(self, msg) -> None:
        n = msg.header.episode
        if msg.start:
            try:
                world = json.loads(msg.world_json or "{}")
            except json.JSONDecodeError:
                world = {}
            self.ended.discard(n)
            obstacle = f", obstacle {world['obstacle']} {world.get('motion', '')}".rstrip() if world.get("obstacle") else ""
            self.text("episode", f"episode {n} starts: {msg.task or world.get('task', '?')}, seed {msg.seed}{obstacle}")
            for lane in ("mode", "stage", "gripper"):
                self.states.pop(lane, None)
            self.reachable = True
            self.state("episode", f"episode {n}")
        else:
            self.ended.add(n)
            outcome = _outcome_name(msg.outcome)
            self.text("episode", f"episode {n} ends: {outcome} after {msg.steps} steps ({msg.duration:.2f} s of cell time)"
                      + (" (the session's last)" if msg.last else ""), _OUTCOME_LEVEL.get(outcome, "WARN"))
            for lane in ("episode", "mode", "stage", "gripper", "safety"):   # perception starts the next one clear
                self.state(lane, "")

    def safety(self, msg) -> None:
        unknown = f" ({len(msg.unknown)} unknown object(s))" if msg.unknown else ""
        if msg.halt:
            self.text("safety", f"halt: {msg.reason or 'no reason given'}{unknown}", "WARN")
        else:
            self.text("safety", f"clear: {msg.reason or 'no reason given'}", "INFO")
        self.state("safety", "halt" if msg.halt else "clear")

    def stats(self, msg) -> None:
        lost = sum(t.lost for t in msg.topics)
        malformed = sum(t.malformed for t in msg.topics)
        if msg.error:
            self.text("nodes", f"node {msg.node or '?'} stopped: {msg.error}", "ERROR")
        summary = (f"node {msg.node or '?'}: published {sum(t.published for t in msg.topics)}, "
                   f"received {sum(t.received for t in msg.topics)}, lost {lost}, malformed {malformed}")
        self.text("nodes", summary, "WARN" if lost or malformed else "DEBUG")


def _own_step(suffix: str, msg) -> int | None:
    if suffix in ("robot/state", "twin/state", "planner/decision"):
        return int(msg.step)
    if suffix == "robot/command":
        return int(msg.for_step)
    if suffix == "episode":
        return 0 if msg.start else int(msg.steps)
    return None


def _foxglove_stamp(suffix: str, msg) -> float:
    if suffix == "tf":
        return _stamp(msg.transforms[0].timestamp) if msg.transforms else math.nan
    if suffix == "twin/scene":
        return _stamp(msg.entities[0].timestamp) if msg.entities else math.nan
    return _stamp(msg.timestamp) if msg.DESCRIPTOR.fields_by_name.get("timestamp") else math.nan


def _scene_path(entity_id: str) -> str:
    parts = [p for p in entity_id.split("/") if p]
    if parts and parts[0] == "twin":
        parts = parts[1:]
    return "world/twin/" + "/".join(_path_part(p) for p in parts or ["scene"])


def _link_boxes(rr, link: str):
    """A link's collision boxes in its own frame: what the twin's distance and PhysX see."""
    from planning.transforms import matrix_to_quat
    from twin.robot import LINK_PARTS, part_boxes

    local, half = part_boxes(link)
    quats = [matrix_to_quat(m[:3, :3]) for m in local]
    colors = [tuple(int(255 * c) for c in p.color) for p in LINK_PARTS[link]]
    return rr.Boxes3D(centers=local[:, :3, 3], half_sizes=half,
                      quaternions=[rr.Quaternion(xyzw=[q[1], q[2], q[3], q[0]]) for q in quats],
                      colors=colors, fill_mode="solid")


# ---------------------------------------------------------------------------------------------- conversion

def convert(log: str | Path, output: str | Path | None = None, *, progress: bool = False) -> ViewReport:
    """Write ``log`` as a rerun recording at ``output`` (default: the log's name with ``.rrd``).

    A damaged log is read as far as it goes (``ViewReport.damage`` says where it broke); a file that is
    not MCAP is a ConfigError naming it. The recording goes to ``<output>.partial`` first and is renamed
    when complete, so a crash leaves no half file under the real name."""
    rr = _rr()
    log = Path(log)
    output = Path(output) if output is not None else log.with_suffix(".rrd")
    if output.resolve() == log.resolve():
        raise ConfigError(f"the recording would overwrite the log {log}; give -o another file (e.g. {log.with_suffix('.rrd')})")
    start = time.monotonic()
    try:
        reader = LogReader(log, strict=False)
        meta = reader.metadata()
        counts = reader.counts()
    except LogFormatError as exc:
        raise ConfigError(f"{log}: cannot view it: {exc}") from exc
    output.parent.mkdir(parents=True, exist_ok=True)
    partial = output.with_name(output.name + ".partial")
    rec = rr.RecordingStream("twincell")
    rec.set_log_time_enabled(False)     # rerun's own log_time/log_tick would be conversion time, not cell time
    rec.set_log_tick_enabled(False)
    rec.save(partial)
    report = ViewReport(str(output))
    try:
        rec.send_blueprint(cell_blueprint(), make_active=True, make_default=True)
        rec.send_recording_name(log.name)
        head = meta.get("twincell", {})
        if head.get("start_time_ns", "").isdigit():
            rec.send_recording_start_time_nanos(int(head["start_time_ns"]))
        for name in ("twincell", "session"):
            if meta.get(name):
                rec.send_property(_path_part(name), rr.AnyValues(**{_path_part(k): v for k, v in meta[name].items()}))
        conv = _Converter(rec)
        conv.static_setup()
        total = sum(int(c.get("in_file", 0)) for c in counts.values()) or None
        from tqdm import tqdm

        with tqdm(total=total, unit="msg", desc=f"view {log.name}", file=sys.stderr, disable=not progress,
                  mininterval=0.5, leave=False) as bar:
            for m, msg in reader.decoded():
                conv.add(m, msg)
                report.messages += 1
                bar.update(1)
        report.damage = list(reader.damage)
        if report.damage:
            conv._place_now()
            d = report.damage[0]
            conv.text("log", f"{log}: damaged at byte {d.offset}: {d.reason}", "ERROR")
        rec.flush()
        rec.disconnect()
        os.replace(partial, output)
    except BaseException:
        rec.disconnect()
        partial.unlink(missing_ok=True)
        raise
    report.entities = sorted(conv.entities)
    report.seconds = time.monotonic() - start
    return report


# ---------------------------------------------------------------------------------------------- viewer

def _rerun_executable() -> str | None:
    """The ``rerun`` command of this environment (beside the interpreter), else the one on PATH."""
    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.is_file() else shutil.which("rerun")


def open_viewer(rrd: str | Path, wait_s: float = 3.0) -> str | None:
    """Start the rerun viewer on ``rrd``, detached. None when it is up (still running after ``wait_s``),
    else one line saying why it is not (no display, no viewer installed)."""
    exe = _rerun_executable()
    if exe is None:
        return "no rerun viewer found (pip install rerun-sdk==0.41.0, or open the file on another machine)"
    err = tempfile.TemporaryFile()
    try:
        proc = subprocess.Popen([exe, str(rrd)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True)
    except OSError as exc:
        err.close()
        return f"cannot start {exe}: {exc.strerror}"
    try:
        code = proc.wait(timeout=wait_s)
    except subprocess.TimeoutExpired:
        err.close()
        return None
    err.seek(0)
    lines = [re.sub(r"\x1b\[[0-9;]*m", "", x).strip() for x in err.read().decode(errors="replace").splitlines()]
    err.close()
    lines = [x for x in lines if x]
    reason = next((x for x in reversed(lines) if x.lower().startswith("error")), lines[-1] if lines else "")
    if "DISPLAY" in reason:
        reason = "no display (neither DISPLAY nor WAYLAND_DISPLAY is set)"
    return f"the rerun viewer exited with code {code}" + (f": {reason}" if reason else "")


# ---------------------------------------------------------------------------------------------- command

def cmd_view(args: argparse.Namespace) -> int:
    """``twincell view LOG [-o OUT] [--spawn] [--json]``."""
    report = convert(args.log, args.output, progress=not args.json)
    if report.damage:
        d = report.damage[0]
        more = f" (and {len(report.damage) - 1} more damaged place(s))" if len(report.damage) > 1 else ""
        print(f"twincell view: {args.log}: damaged at byte {d.offset}: {d.reason}{more}; the recording has the "
              f"{report.messages} messages that could be read (`twincell recover {args.log} -o fixed.mcap` repairs the log)",
              file=sys.stderr)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(f"{report.output}: {report.messages} messages, {len(report.entities)} entities, "
              f"{Path(report.output).stat().st_size / 1e6:.1f} MB in {report.seconds:.1f} s; open it with `rerun {report.output}`")
    if getattr(args, "spawn", False):
        problem = open_viewer(report.output)
        if problem is not None:
            print(f"twincell view: could not open the viewer: {problem}; the recording is at {report.output}",
                  file=sys.stderr)
            return 1
    return 0
