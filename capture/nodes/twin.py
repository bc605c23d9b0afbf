"""The twin node: on each robot state, the twin state from that state and the newest detections. On a
step where the camera took a frame it waits for that frame's detections first (perception in the loop).

Inputs are matched by episode and sequence numbers, not by arrival order: a robot state of an episode
whose start event has not arrived yet waits for it.
"""

from __future__ import annotations

import time

from capture.cores.twin_update import TwinConfig, TwinCore
from capture.messages import Detections, EpisodeEvent, RobotState
from capture.nodes.base import NodeContext, is_last_end, log


def main(ctx: NodeContext) -> None:
    s = ctx.settings
    core = TwinCore(TwinConfig(cell=ctx.bus.config.cell, task=s.task, obstacle=s.obstacle, motion=s.motion,
                               source=s.source))
    det_topic = core.config.detections_topic
    types = {"robot/state": RobotState, det_topic: Detections, "episode": EpisodeEvent}
    sub = ctx.bus.subscribe(*types)
    ctx.bus.announce()
    starts: dict[int, EpisodeEvent] = {}
    pending: list[tuple] = []       # (robot state, sequence, arrival)
    latest = None                   # (detections, sequence) of the current episode
    by_camera: dict[int, tuple] = {}
    by_robot_seq: dict[int, tuple] = {}
    last_episode, late = None, 0
    finished: set[int] = set()
    wait = s.perception_timeout if s.clock == "lockstep" else 0.2
    while not ctx.stop.is_set():
        sample = sub.get(timeout=0.05)
        if sample is not None:
            suffix = ctx.suffix(sample)
            msg = ctx.decode(sample, types.get(suffix))
            if msg is None:
                continue
            if suffix == "episode":
                if msg.start:
                    starts[msg.header.episode] = msg
                elif is_last_end(msg):
                    last_episode = msg.header.episode
            elif suffix == det_topic:
                if msg.ground_truth:
                    by_robot_seq[msg.header.inputs[0].sequence if msg.header.inputs else 0] = (msg, sample.sequence)
                else:
                    by_camera[msg.camera_sequence] = (msg, sample.sequence)
            else:
                pending.append((msg, sample.sequence, time.monotonic()))
        while pending:
            robot, r_seq, since = pending[0]
            episode = robot.header.episode
            if episode != core.episode:
                if episode not in starts:
                    break
                core.start_episode(starts.pop(episode), episode)
                latest = None
            if s.source == "truth":
                det = by_robot_seq.pop(r_seq, None)
            elif robot.camera_sequence:
                det = by_camera.pop(robot.camera_sequence, None)
            else:
                det = latest
            if det is None and (s.source == "truth" or robot.camera_sequence) and time.monotonic() - since < wait:
                break
            if det is None:
                if s.source == "truth" or robot.camera_sequence:
                    late += 1
                    if late == 1 or late % 100 == 0:
                        log(ctx.name, f"{late} robot state(s) went on without their frame's detections")
                det = latest
            latest = det
            pending.pop(0)
            ctx.publish(core.update((robot, r_seq), det))
            if robot.final:
                finished.add(episode)
        if last_episode is not None and last_episode in finished:
            return
