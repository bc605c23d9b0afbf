"""The planner node: one command per robot state, computed from the twin state of that step. It halts
on perception's safety events: their state travels with the detections into the twin state.

Inputs are matched by (episode, step), not by arrival order; a state of an episode whose start event
has not arrived yet waits for it.
"""

from __future__ import annotations

from capture.cores.planner import PlannerCore
from capture.messages import EpisodeEvent, RobotState, TwinState
from capture.nodes.base import NodeContext, log
from capture.nodes.configs import planner_config


def main(ctx: NodeContext) -> None:
    core = PlannerCore(planner_config(ctx.settings))
    types = {"twin/state": TwinState, "robot/state": RobotState, "episode": EpisodeEvent}
    sub = ctx.bus.subscribe(*types)
    ctx.bus.announce()
    robots: dict[tuple[int, int], tuple] = {}  # (episode, step) -> (robot state, sequence)
    twins: list[tuple] = []
    episodes, halted = ctx.episodes, False
    while not ctx.stop.is_set():
        got = ctx.receive(sub, types, 0.2)
        if got is None:
            continue
        suffix, msg, sample = got
        if suffix == "robot/state":
            robots[(msg.header.episode, msg.step)] = (msg, sample.sequence)
        elif suffix == "twin/state":
            twins.append((msg, sample.sequence))
        while twins:
            twin = twins[0]
            episode = twin[0].header.episode
            if episode != core.episode:
                if episode not in episodes.starts:
                    break
                core.start_episode(episodes.starts.pop(episode), episode)
                halted = False
            robot = robots.pop((episode, twin[0].step), None)
            if robot is None:
                break
            twins.pop(0)
            if robot[0].final:  # the episode is over: nothing to command
                episodes.finished.add(episode)
                continue
            if twin[0].halt != halted:
                halted = twin[0].halt
                log(ctx.name, f"episode {episode} step {twin[0].step}: " +
                    (f"halt: {twin[0].halt_reason}" if halted else "resume"))
            ctx.publish(core.decide(twin, robot))
            for key in [k for k in robots if k[0] < episode or (k[0] == episode and k[1] < twin[0].step)]:
                del robots[key]
        if episodes.session_over:
            return
