"""The twin node: on each robot state, the twin state from that state and the detections it rests on.

Which detections a robot state rests on is fixed, so that a lockstep session is the same whatever the
machine's load: those of the camera frame ``perception_lag`` frames before the newest one taken (with
lag 1 the plant renders the next frame while perception works on the last, and the pipeline uses both
cores; lag 0 waits for the frame of the same step). In realtime a state rests on the obstacle's
detections of its own frame (``perception/obstacle``, which perception sends a few ms after the frame,
before it fits the rest) and on the newest whole detections that have come by then: the obstacle moves
by itself, the targets only when the arm moves them. It goes on without its frame's obstacle after
0.2 s, with the newest it has. Inputs are matched by episode and sequence numbers, not by arrival
order: a robot state of an episode whose start event has not arrived yet waits for it.
"""

from __future__ import annotations

import time

from capture.cores.twin_update import RestingFrame, TwinCore
from capture.messages import Detections, EpisodeEvent, RobotState
from capture.nodes.base import NodeContext, log
from capture.nodes.configs import twin_config


def main(ctx: NodeContext) -> None:
    s = ctx.settings
    core = TwinCore(twin_config(s))
    det_topic = core.config.detections_topic
    fast = s.clock == "realtime" and s.source != "truth"  # the obstacle ahead of the frame's other objects
    types = {"robot/state": RobotState, det_topic: Detections, "episode": EpisodeEvent}
    if fast:
        types["perception/obstacle"] = Detections
    sub = ctx.bus.subscribe(*types)
    ctx.bus.announce()
    episodes = ctx.episodes
    pending: list[tuple] = []       # (robot state, sequence, arrival)
    latest = None                   # (detections, sequence) of the current episode
    by_camera: dict[int, tuple] = {}
    obstacles: dict[int, tuple] = {}  # camera sequence -> the obstacle's detections (realtime)
    by_robot_seq: dict[int, tuple] = {}
    late = 0
    lag = s.perception_lag if s.clock == "lockstep" else 0
    frames = RestingFrame(lag)
    wait = s.perception_timeout if s.clock == "lockstep" else 0.2
    while not ctx.stop.is_set():
        got = ctx.receive(sub, types, 0.05)
        if got is not None:
            suffix, msg, sample = got
            if suffix == "perception/obstacle":
                obstacles[msg.camera_sequence] = (msg, sample.sequence)
            elif suffix == det_topic:
                if msg.ground_truth:
                    by_robot_seq[msg.header.inputs[0].sequence if msg.header.inputs else 0] = (msg, sample.sequence)
                else:
                    by_camera[msg.camera_sequence] = (msg, sample.sequence)
            elif suffix == "robot/state":
                pending.append((msg, sample.sequence, time.monotonic()))
        while pending:
            robot, r_seq, since = pending[0]
            episode = robot.header.episode
            if episode != core.episode:
                if episode not in episodes.starts:
                    break
                core.start_episode(episodes.starts.pop(episode), episode)
                latest, frames = None, RestingFrame(lag)
            obstacle = None
            if s.source == "truth":
                wanted, det = r_seq, by_robot_seq.get(r_seq)
            else:
                wanted = frames.wanted(robot.camera_sequence)
                det = by_camera.get(wanted) if wanted else None
                if fast:
                    obstacle = obstacles.get(wanted) if wanted else None
                    # The newest whole detections of this episode: the last episode's show its world, not this one's.
                    newest = max((c for c in by_camera if c <= wanted and by_camera[c][0].header.episode == episode),
                                 default=0)
                    det = by_camera[newest] if newest else None
            awaited = obstacle if fast else det  # what the state waits for: its frame's obstacle, or detections
            if awaited is None and wanted and time.monotonic() - since < wait:
                break  # not here yet: wait for it (in order)
            if awaited is None and wanted:
                late += 1
                if late == 1 or late % 100 == 0:
                    log(ctx.name, f"{late} robot state(s) went on without the detections they rest on")
            pending.pop(0)
            for part in core.update_stages((robot, r_seq), det if det is not None else latest, obstacle):
                ctx.publish(part)  # the state first: the planner waits for it, not for the scene
            latest = det if det is not None else latest
            if robot.final:
                episodes.finished.add(episode)
            by_robot_seq.pop(r_seq, None)
            for cam in [c for c in by_camera if c < (newest if fast else wanted)]:
                del by_camera[cam]
            for cam in [c for c in obstacles if c < wanted]:
                del obstacles[cam]
        if episodes.session_over:
            return
