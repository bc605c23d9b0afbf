"""The plant node: runs the session's episodes on its own SAPIEN cell and publishes robot state, the
camera, the tf and the episode events; executes the commands that answer its robot states."""

from __future__ import annotations

import time

from capture.cores.plant import PlantCore
from capture.messages import EpisodeOutcome, RobotCommand
from capture.nodes.base import NodeContext, log
from capture.nodes.configs import plant_config

EXPECTED = {"perception": {"recorder", "perception", "twin", "planner"}, "truth": {"recorder", "twin", "planner"}}


def main(ctx: NodeContext) -> None:
    s = ctx.settings
    core = PlantCore(plant_config(s))
    commands = ctx.bus.subscribe("robot/command")
    ctx.bus.announce()
    missing = ctx.bus.wait_for_nodes(EXPECTED[s.source], timeout=60.0, stop=ctx.stop)
    if ctx.stop.is_set():
        return
    if missing:
        raise RuntimeError(f"nodes {sorted(missing)} did not come up within 60 s")
    time.sleep(0.3)  # their subscriptions reach this session's routing tables
    period = 0.05
    for episode, seed in enumerate(s.seeds):
        if ctx.stop.is_set():
            break
        ctx.publish(core.start_episode(episode, seed, last=episode == len(s.seeds) - 1))
        tick = time.monotonic()
        while not core.done:
            if ctx.stop.is_set():
                ctx.publish([core.end_event(EpisodeOutcome.EPISODE_OUTCOME_ABORTED)])
                break
            step = core.state.step
            deadline = tick + period if s.clock == "realtime" else time.monotonic() + s.command_timeout
            command, sequence = _wait_command(ctx, commands, step, deadline)
            if command is None and s.clock == "lockstep" and not ctx.stop.is_set():
                log(ctx.name, f"no command for step {step} within {s.command_timeout} s: aborting the episode")
                ctx.publish([core.end_event(EpisodeOutcome.EPISODE_OUTCOME_ABORTED)])
                ctx.stop.set()
                break
            if ctx.stop.is_set():
                continue
            ctx.publish(core.step(command, sequence))
            if s.clock == "realtime":
                tick += period
                time.sleep(max(0.0, tick - time.monotonic()))


def _wait_command(ctx: NodeContext, commands, step: int, deadline: float):
    """The command answering ``step``, or (None, 0) at the deadline; stale and malformed ones are skipped."""
    while not ctx.stop.is_set():
        sample = commands.get(timeout=min(0.1, max(0.0, deadline - time.monotonic())))
        if sample is None:
            if time.monotonic() >= deadline:
                return None, 0
            continue
        command = ctx.decode(sample, RobotCommand)
        if command is not None and command.for_step == step:
            return command, sample.sequence
    return None, 0
