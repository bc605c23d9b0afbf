"""The session's clock: where a message of a log sits in time, for ``twincell view`` and ``twincell explain``.

The cell's clock restarts at 0 s with every episode, so a session's time lays its episodes end to end:
an episode starts where the ones before it end. ``explain --at`` counts in that time and ``view`` draws
on it, so both work it out here, once. Here too: the stamp of a Foxglove message (it has no header),
which episode such a message belongs to, and the control step each message rests on.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

__all__ = ["TIMELINES", "STEP_BASE", "SessionTimeline", "MessageClock", "foxglove_stamp", "own_step"]

TIMELINES = ("cell_time", "step", "wall_time")
STEP_BASE = 10_000          # step timeline: episode * STEP_BASE + control step (episodes last at most 1500 steps)

# A Foxglove message has no header: it belongs to the episode of the last header from the node that sent it.
_SIBLING = {"camera/color": "robot/state", "camera/depth": "robot/state", "camera/calibration": "robot/state",
            "tf": "robot/state", "twin/scene": "twin/state", "perception/poses": "perception/detections"}


def _seconds(ts) -> float:
    return ts.seconds + ts.nanos * 1e-9


def foxglove_stamp(message: Any) -> float | None:
    """The sensor stamp, in s of its episode's cell time, of a Foxglove-schema message: its own
    ``timestamp`` (RawImage, CameraCalibration, PosesInFrame), the first transform's (FrameTransforms),
    the first entity's, else the first deletion's (SceneUpdate). None when it carries no stamp (an empty
    FrameTransforms or SceneUpdate, a message of another schema): what stands in for it is the caller's call."""
    fields = message.DESCRIPTOR.fields_by_name
    if "timestamp" in fields:
        return _seconds(message.timestamp)
    for name in ("transforms", "entities", "deletions"):
        if name in fields and len(items := getattr(message, name)):
            return _seconds(items[0].timestamp)
    return None


def own_step(suffix: str, msg: Any) -> int | None:
    """The control step a message names itself, if its topic's messages name one."""
    if suffix in ("robot/state", "twin/state", "planner/decision"):
        return int(msg.step)
    if suffix == "robot/command":
        return int(msg.for_step)
    if suffix == "episode":
        return 0 if msg.start else int(msg.steps)
    return None


class SessionTimeline:
    """A session's episodes laid end to end: where each starts on the session's time and how far its
    own clock (from 0 s) has got. An episode seen for the first time starts where the session so far
    ends; an episode's length only grows."""

    def __init__(self) -> None:
        self.starts: dict[int, float] = {}
        self.lengths: dict[int, float] = {}

    @classmethod
    def of_lengths(cls, lengths: dict[int, float], episodes: Iterable[int] = ()) -> SessionTimeline:
        """The episodes of ``lengths`` and ``episodes`` in number order, each as long as ``lengths`` says
        (0 s where it says nothing): a whole log at once."""
        timeline = cls()
        for episode in sorted(set(lengths) | set(episodes)):
            timeline.start(episode)
            timeline.reach(episode, lengths.get(episode, 0.0))
        return timeline

    @property
    def end(self) -> float:
        """Where the session so far ends: the latest end of its episodes (0 s before any)."""
        ends = [self.starts[e] + self.lengths.get(e, 0.0) for e in self.starts]
        return max(ends) if ends else 0.0

    def start(self, episode: int) -> float:
        """Where ``episode`` starts on the session's time (a new one: at the session's end so far)."""
        if episode not in self.starts:
            self.starts[episode] = self.end
        return self.starts[episode]

    def reach(self, episode: int, stamp: float) -> None:
        """``episode``'s own clock has got to ``stamp`` s (a stamp that is not finite says nothing)."""
        if math.isfinite(stamp):
            self.lengths[episode] = max(self.lengths.get(episode, 0.0), stamp)

    def spans(self) -> list[tuple[int, float, float]]:
        """(episode, start, end) on the session's time, in the order the episodes started."""
        return [(e, s, s + self.lengths.get(e, 0.0)) for e, s in self.starts.items()]

    def locate(self, at: float) -> tuple[int, float]:
        """(episode, s of its own cell time) of the session time ``at``: the episode whose span holds
        it, else the last one. The timeline must have an episode."""
        spans = self.spans()
        episode, begin, _ = next((s for s in spans if s[1] <= at < s[2]), spans[-1])
        return episode, at - begin


class MessageClock:
    """Places the messages of a log, read in log order, on the session's cell time and the step
    timeline. A message with a header is where its header says; a Foxglove message is at its own stamp,
    in the episode of the node that sent it (the last header from its sibling topic). A message without
    a step lands on the step of the robot state of its stamp (the sensor data it rests on), else of the
    episode's last robot state."""

    def __init__(self) -> None:
        self.timeline = SessionTimeline()
        self.steps: dict[tuple[int, int], int] = {}
        self.last_step: dict[int, int] = {}
        self.by_suffix: dict[str, int] = {}
        self.episode = 0                        # of the last header
        self.now: tuple[int, float] = (0, 0.0)  # (episode, stamp) of the last message placed

    def place_message(self, suffix: str, msg: Any) -> tuple[float, int]:
        """(session cell time, step timeline value) of a decoded message of the topic ``suffix``."""
        if suffix.split("/", 1)[0] == "stats":  # a node's closing stats: their header carries no time; now it is
            return self.place_now()
        if "header" in msg.DESCRIPTOR.fields_by_name:
            episode, stamp = int(msg.header.episode), float(msg.header.stamp)
            self.by_suffix[suffix] = self.episode = episode
            step = own_step(suffix, msg)
            if suffix == "robot/state":
                self.steps[(episode, _key(stamp))] = step
                self.last_step[episode] = step
            return self.place(episode, stamp, step)
        return self.place(self.by_suffix.get(_SIBLING.get(suffix, ""), self.episode), foxglove_stamp(msg))

    def place_now(self) -> tuple[float, int]:
        """Where the last message placed was: for what has no time of its own."""
        episode, stamp = self.now
        return self.place(episode, stamp)

    def place(self, episode: int, stamp: float | None, step: int | None = None) -> tuple[float, int]:
        """(session cell time, step timeline value) of a message of ``episode`` at ``stamp`` (None or not
        finite: the latest stamp of the episode so far)."""
        offset = self.timeline.start(episode)
        if stamp is not None and math.isfinite(stamp):
            self.timeline.reach(episode, stamp)
        else:
            stamp = self.timeline.lengths.get(episode, 0.0)
        if step is None:
            step = self.steps.get((episode, _key(stamp)), self.last_step.get(episode, 0))
        self.now = (episode, stamp)
        return offset + stamp, episode * STEP_BASE + int(step)


def _key(stamp: float) -> int:
    return int(round(stamp * 1e6))
