"""Decoded log messages become rerun data on one recording stream: the cell's entities, plots, state
lanes and event log, each message where ``replay.timeline``'s clock places it.

Apart from the file handling (``replay.view``) and the layout (``replay.blueprint``) so that it is only
this: one handler per topic, and content that does not fit becomes a warning in ``events/``, never an
exception.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

import numpy as np

from capture.logfile import LogMessage
from capture.messages import EpisodeOutcome, PlannerMode, split_key
from replay.explain import switch_name
from replay.timeline import MessageClock
from twincell.errors import ConfigError

__all__ = ["Converter", "import_rerun", "path_part"]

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


def import_rerun():
    """rerun, imported where it is used (``twincell --help`` must not pay for it)."""
    try:
        import rerun
    except ImportError as exc:  # pragma: no cover - rerun-sdk is a declared dependency
        from twincell.errors import DependencyNotInstalled

        raise DependencyNotInstalled("twincell view needs rerun: pip install rerun-sdk==0.41.0") from exc
    return rerun


def _cap(x: float, cap: float) -> float:
    """A distance or age for plotting: infinities and anything past ``cap`` drawn at ``cap``."""
    return cap if not math.isfinite(x) or x > cap else (-cap if x < -cap else float(x))


def path_part(name: str) -> str:
    """A name as one part of an entity path: what rerun does not take there becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", name) or "_"


def _matrix(values) -> np.ndarray | None:
    return np.asarray(values, dtype=float).reshape(4, 4) if len(values) == 16 else None


def _outcome_name(outcome: int) -> str:
    try:
        return EpisodeOutcome.Name(outcome).removeprefix("EPISODE_OUTCOME_").lower()
    except ValueError:
        return f"outcome {outcome}"


class Converter:
    """Turns decoded log messages into rerun data on one recording stream. Every handler takes the
    message and its placement; bad content becomes a warning in ``events/``, never an exception."""

    def __init__(self, rec) -> None:
        self.rr = import_rerun()
        self.rec = rec
        self.clock = MessageClock()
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
        """Draw one log message (``msg`` None: its payload did not parse)."""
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
            self.place_now()
            self.text("log", f"malformed message on {m.topic} (sequence {m.sequence}): it does not parse", "WARN")
            return
        self._set(*self.clock.place_message(suffix, msg))
        handler(msg)

    def place_now(self) -> None:
        """Put what comes next where the last message was (it has no time of its own)."""
        self._set(*self.clock.place_now())

    def _set(self, cell_time: float, step: int) -> None:
        self.rec.set_time("cell_time", duration=cell_time)
        self.rec.set_time("step", sequence=step)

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
                path = f"world/robot/{path_part(name)}"
                if name not in self.links_drawn:
                    self.links_drawn.add(name)
                    self.log(path, _link_boxes(rr, name), static=True)
            elif name == "camera":
                path = "world/camera"
            else:
                path = f"world/frames/{path_part(name)}"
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
            path = f"world/{source}/{path_part(det.label)}"
            self.transform(path, pose)
            self.log(path, rr.Boxes3D(half_sizes=[half], colors=[color], labels=[label], fill_mode="majorwireframe"))
        for label in self.shown[source] - seen:
            self.log(f"world/{source}/{path_part(label)}", rr.Clear(recursive=False))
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


def _scene_path(entity_id: str) -> str:
    parts = [p for p in entity_id.split("/") if p]
    if parts and parts[0] == "twin":
        parts = parts[1:]
    return "world/twin/" + "/".join(path_part(p) for p in parts or ["scene"])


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

