"""A session's cores wired together in one process, lockstep, without a bus: the closed loop of a live
lockstep session (plant → perception → twin → planner → plant), for re-running a logged episode's
world under other planner parameters.

The wiring follows the nodes exactly: perception takes each frame with the tf of its control period;
the twin rests each robot state on the detections of the frame ``perception_lag`` frames before the
newest (or, fed by the plant's truth, on the truth of the same state), else on the newest it has; the
planner answers every robot state but the final one. So, with the logged settings, the loop gives the
logged episode back (a test holds it to that).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from capture.cores.convert import Output
from capture.cores.twin_update import RestingFrame
from capture.messages import EpisodeOutcome
from capture.nodes.base import SessionSettings

__all__ = ["EpisodeRun", "run_episode", "Loop", "simulated"]


@dataclass(frozen=True)
class EpisodeRun:
    episode: int
    seed: int
    outcome: int         # EpisodeOutcome
    steps: int
    min_d_ro: float      # m, the twin's closest robot-obstacle distance
    rl_steps: int        # decisions the policy took
    halted_steps: int


class Loop:
    """The four cores of one session (perception only when the twin is fed by it)."""

    def __init__(self, settings: SessionSettings, planner_changes: dict | None = None, policy=None) -> None:
        from capture.cores.perception import PerceptionCore
        from capture.cores.planner import PlannerCore
        from capture.cores.plant import PlantCore
        from capture.cores.twin_update import TwinCore
        from capture.nodes.configs import perception_config, planner_config, plant_config, twin_config

        self.settings = settings
        self.plant = PlantCore(plant_config(settings))
        self.perception = PerceptionCore(perception_config(settings)) if settings.source == "perception" else None
        self.twin = TwinCore(twin_config(settings))
        self.planner = PlannerCore(planner_config(settings, **(planner_changes or {})), policy=policy)

    def run(self, episode: int, seed: int, last: bool = True,
            on_output: Callable[[Output], None] | None = None, world=None) -> EpisodeRun:
        """One episode from its seed to its end (success, collision or max_steps); ``on_output`` sees
        every message the cores make, in the order they make them. ``world``: a logged episode's world
        (``replay.world.LoggedWorld``) on the seed's job, in place of the seed's own."""
        from capture.messages import PlannerMode

        emit = on_output or (lambda _: None)
        lag = self.settings.perception_lag
        outputs = self.plant.start_episode(episode, seed, last=last, world=world)
        start = next(o.message for o in outputs if o.suffix == "episode")
        self.twin.start_episode(start, episode)
        self.planner.start_episode(start, episode)
        if self.perception is not None:
            self.perception.start_episode(episode, start)
        frames: dict[int, tuple] = {}      # camera sequence -> (detections, its sequence)
        pending_frame: dict[str, tuple] = {}
        latest = None
        resting = RestingFrame(lag)
        min_d_ro, rl, halted = float("inf"), 0, 0
        while True:
            by_suffix: dict[str, list[Output]] = {}
            for o in outputs:
                emit(o)
                by_suffix.setdefault(o.suffix, []).append(o)
            state = by_suffix.get("robot/state")
            if state is None:  # only the end event: the episode is over
                break
            robot = (state[0].message, state[0].sequence)
            truth = by_suffix["plant/truth"][0]
            tf = by_suffix["tf"][0]
            for suffix in ("camera/color", "camera/depth", "camera/calibration"):
                if suffix in by_suffix:
                    pending_frame[suffix] = (by_suffix[suffix][0].message, by_suffix[suffix][0].sequence)
            camera = robot[0].camera_sequence
            if self.perception is not None and camera:
                for o in self.perception.process(episode, pending_frame["camera/color"], pending_frame["camera/depth"],
                                                 pending_frame["camera/calibration"], (tf.message, tf.sequence)):
                    emit(o)
                    if o.suffix == "perception/detections":
                        frames[camera] = (o.message, o.sequence)
            if self.settings.source == "truth":
                det = (truth.message, truth.sequence)
            else:
                wanted = resting.wanted(camera)
                det = frames.get(wanted) if wanted else None
                for old in [c for c in frames if c < wanted]:
                    del frames[old]
            twin_out = self.twin.update(robot, det if det is not None else latest)
            latest = det if det is not None else latest
            for o in twin_out:
                emit(o)
            twin_state = twin_out[0]
            min_d_ro = min(min_d_ro, twin_state.message.d_ro)
            if robot[0].final:
                break
            decision, command = self.planner.decide((twin_state.message, twin_state.sequence), robot)
            emit(decision)
            emit(command)
            rl += decision.message.mode == PlannerMode.PLANNER_MODE_RL
            halted += decision.message.mode == PlannerMode.PLANNER_MODE_HALT
            outputs = self.plant.step(command.message, command.sequence)
        outcome = self.plant.outcome if self.plant.done else EpisodeOutcome.EPISODE_OUTCOME_ABORTED
        return EpisodeRun(episode, seed, int(outcome), int(self.plant.state.step), float(min_d_ro), rl, halted)


def simulated(settings: SessionSettings) -> SessionSettings:
    """A session's settings for re-simulating its episodes in the twin's cell: a real cell's (its robot, its
    networked camera, the real clock) become the lockstep plant's with its camera at the same size and rate."""
    if settings.robot is None:
        return settings
    return dataclasses.replace(settings, robot=None, camera="plant", clock="lockstep", inject=None)


def run_episode(settings: SessionSettings, episode: int, seed: int, planner_changes: dict | None = None,
                render: bool | None = None) -> EpisodeRun:
    """One episode in a fresh loop; ``render`` False runs a perception session's twin on the plant's
    truth instead (fast, but no longer the logged pipeline)."""
    if render is False and settings.source == "perception":
        settings = dataclasses.replace(settings, source="truth")
    return Loop(settings, planner_changes).run(episode, seed)

