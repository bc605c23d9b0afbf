"""``twincell verify``: re-run the cores of a session on its log and compare every output byte for byte.

Each core is fed exactly the inputs its logged outputs name in their headers (perception: the frame's
colour, depth, calibration and tf; the twin: the robot state and the detections, and in realtime the
obstacle's detections of a newer frame; the planner: the twin state and the robot state), in the order its topic's sequence numbers say. The plant is re-simulated,
physics only, from each episode's seed and the commands its logged robot states say it executed; its
episode events (with the world), robot states, tf and true poses must come out the same. Outputs are
serialized as the bus does (deterministic protobuf) and compared with the logged bytes; a difference
is reported with the fields that differ and by how much.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


from capture.cores.convert import Output
from capture.messages import EpisodeOutcome, Message
from capture.session import version_differences
from replay import tolerance
from replay.logged import Logged, LoggedSession, MalformedMessage
from replay.timeline import SessionTimeline, foxglove_stamp, session_starts
from twincell import numerics
from twincell.errors import ConfigError

__all__ = ["CORES", "EXIT_CODES", "REAL_WORLD", "FieldDiff", "Divergence", "VerifyReport", "verify", "field_diffs",
           "verify_logs", "batch_verdict", "batch_summary"]

CORES = ("perception", "twin", "planner", "plant")
_NOT_RESIMULATED = {"camera/color", "camera/depth", "camera/calibration"}  # the plant's re-run renders nothing
REAL_WORLD = ("not re-simulated: the world is real (a robot ran the episodes, not the plant); its robot states, "
              "tf and episode events are the inputs the other cores are checked on")


@dataclass(frozen=True)
class FieldDiff:
    field: str
    logged: Any
    replayed: Any
    delta: float | None = None  # |replayed - logged| for numbers

    def __str__(self) -> str:
        d = f" (Δ {self.delta:.3g})" if self.delta is not None else ""
        return f"{self.field}: {_short(self.logged)} → {_short(self.replayed)}{d}"


@dataclass(frozen=True)
class Divergence:
    """Where a re-run first differs from the log. ``kind``: differs (both have the message), missing
    (the re-run produced a message the log lacks), unproduced (the log has one the re-run did not make)."""

    core: str
    topic: str
    sequence: int
    episode: int
    stamp: float          # s of cell time in the message's header
    log_seconds: float    # s into the log (its receipt)
    kind: str
    fields: tuple[FieldDiff, ...] = ()
    # (publish time in ns, place in the log): the first divergence is the first published. The log is in
    # receive order, and a robot state can reach the recorder before the command it executed.
    order: tuple[int, int] = field(default=(0, 0), compare=False)

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out.pop("order")
        out["fields"] = [{k: _jsonable(v) for k, v in dataclasses.asdict(f).items()} for f in self.fields]
        return out

    def __str__(self) -> str:
        where = (f"{self.topic} #{self.sequence} (episode {self.episode}, cell time {self.stamp:.2f} s, "
                 f"{self.log_seconds:.2f} s into the log)")
        if self.kind == "missing":
            return f"{where}: the {self.core} re-run produced it, the log does not have it"
        if self.kind == "unproduced":
            return f"{where}: logged, but the {self.core} re-run did not produce it (or its inputs are not in the log)"
        if self.kind == "malformed":
            return f"{self.topic} #{self.sequence} ({self.log_seconds:.2f} s into the log): the payload does not parse"
        if not self.fields:
            return f"{where}: same values, different bytes"
        return f"{where}: " + "; ".join(str(f) for f in self.fields)


@dataclass
class CoreResult:
    checked: int = 0
    divergent: int = 0
    first: Divergence | None = None
    skipped: str | None = None
    equivalent: int = 0  # with tolerances: messages whose bytes differ but every field is within its tolerance
    max_delta: dict[str, float] = field(default_factory=dict)  # field path (no indices) -> largest Δ seen

    def to_dict(self) -> dict:
        return {"checked": self.checked, "divergent": self.divergent, "skipped": self.skipped,
                "equivalent": self.equivalent, "max_delta": dict(sorted(self.max_delta.items())),
                "first_divergence": self.first.to_dict() if self.first else None}


@dataclass
class VerifyReport:
    log: str
    cores: dict[str, CoreResult]
    seconds: float
    log_seconds: float  # s of cell time the log covers
    warnings: list[str] = field(default_factory=list)
    damaged: bool = False

    @property
    def messages_checked(self) -> int:
        return sum(c.checked for c in self.cores.values())

    @property
    def first_divergence(self) -> Divergence | None:
        firsts = [c.first for c in self.cores.values() if c.first is not None]
        return min(firsts, key=lambda d: d.order) if firsts else None

    @property
    def identical(self) -> bool:
        return (self.first_divergence is None and self.messages_checked > 0 and not self.damaged
                and not any(c.equivalent for c in self.cores.values()))

    @property
    def verdict(self) -> str:
        """identical (byte for byte), equivalent (every difference within ``replay.tolerance``; only when
        verify was asked for tolerances), diverged, or damaged / empty."""
        if self.identical:
            return "identical"
        if self.first_divergence is not None:
            return "diverged"
        if self.damaged:
            return "damaged"
        if any(c.equivalent for c in self.cores.values()):
            return "equivalent"
        return "empty"

    @property
    def max_delta(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for c in self.cores.values():
            for k, v in c.max_delta.items():
                out[k] = max(v, out.get(k, 0.0))
        return dict(sorted(out.items()))

    def to_dict(self) -> dict:
        first = self.first_divergence
        return {"identical": self.identical, "verdict": self.verdict, "max_delta": self.max_delta,
                "messages_checked": self.messages_checked,
                "first_divergence": first.to_dict() if first else None, "seconds": round(self.seconds, 3),
                "log_seconds": round(self.log_seconds, 3),
                "speed": round(self.log_seconds / self.seconds, 1) if self.seconds > 0 else None,
                "cores": {k: v.to_dict() for k, v in self.cores.items()}, "log": self.log,
                "damaged": self.damaged, "warnings": self.warnings}


# -- comparing ---------------------------------------------------------------------------------
def field_diffs(logged: Message, replayed: Message, prefix: str = "", limit: int = 8,
                every: bool = False) -> list[FieldDiff]:
    """The fields in which two messages of one type differ, depth first, at most ``limit``: a repeated
    field reports its first differing element and its length (``every``: each differing element)."""
    out: list[FieldDiff] = []
    for fd in replayed.DESCRIPTOR.fields:
        if len(out) >= limit:
            break
        a, b, name = getattr(logged, fd.name), getattr(replayed, fd.name), prefix + fd.name
        if a == b:
            continue
        if fd.message_type is not None and fd.message_type.GetOptions().map_entry:
            da, db = dict(a), dict(b)
            for k in sorted(set(da) | set(db), key=str):
                if da.get(k) != db.get(k):
                    out.append(_scalar(f"{name}[{k!r}]", da.get(k), db.get(k)))
        elif fd.is_repeated:
            if len(a) != len(b):
                out.append(FieldDiff(f"len({name})", len(a), len(b), float(abs(len(a) - len(b)))))
            for i, (x, y) in enumerate(zip(a, b)):
                if x != y:
                    if fd.message_type is not None:
                        out.extend(field_diffs(x, y, f"{name}[{i}].", limit - len(out), every))
                    else:
                        out.append(_scalar(f"{name}[{i}]", x, y))
                    if not every or len(out) >= limit:
                        break
        elif fd.message_type is not None:
            out.extend(field_diffs(a, b, name + ".", limit - len(out), every))
        else:
            out.append(_scalar(name, a, b))
    return out[:limit]


def _scalar(name: str, a, b) -> FieldDiff:
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (a, b))
    delta = abs(float(b) - float(a)) if numeric else None
    return FieldDiff(name, a, b, delta)


class _Checker:
    """Compares one core's outputs with the log and keeps its count and first divergence."""

    def __init__(self, name: str, log: LoggedSession, skip: frozenset[str] = frozenset(),
                 tolerant: bool = False) -> None:
        self.name, self.log, self.skip, self.tolerant = name, log, skip, tolerant
        self.result = CoreResult()
        self.produced: dict[str, set[int]] = {}

    def check(self, outputs: list[Output], trigger: Logged) -> None:
        for out in outputs:
            if out.suffix in self.skip:
                continue
            self.produced.setdefault(out.suffix, set()).add(out.sequence)
            self.result.checked += 1
            logged = self.log.get(out.suffix, out.sequence)
            payload = out.message.SerializeToString(deterministic=True)
            if logged is not None and logged.raw.data == payload:
                continue
            if logged is None:
                self._diverged(out.suffix, out.sequence, out.message, trigger, "missing", ())
            elif self.tolerant and self._equivalent(logged.message, out.message):
                self.result.equivalent += 1
            else:
                self._diverged(out.suffix, out.sequence, out.message, logged, "differs",
                               tuple(field_diffs(logged.message, out.message)))

    def _equivalent(self, logged: Message, replayed: Message) -> bool:
        """Every field that differs is a number within its tolerance; the largest Δ per field is kept."""
        diffs = field_diffs(logged, replayed, limit=100_000, every=True)
        if not tolerance.within(diffs):
            return False
        for d in diffs:
            key = tolerance.normalise(d.field)
            self.result.max_delta[key] = max(d.delta, self.result.max_delta.get(key, 0.0))
        return True

    def guard(self, step: Callable[[Logged], Any], logged: Logged) -> Any:
        """``step(logged)``, with a logged payload that does not parse counted as a divergence there."""
        try:
            return step(logged)
        except MalformedMessage as exc:
            bad = exc.logged
            self.result.divergent += 1
            if self.result.first is None or _order(bad) < self.result.first.order:
                self.result.first = Divergence(self.name, bad.raw.topic, bad.raw.sequence, -1, 0.0,
                                               self.log.since_start(bad), "malformed", (), _order(bad))
            return None

    def unproduced(self, suffix: str, message: Message, logged: Logged) -> None:
        """A logged output whose logged inputs are not all in the log: it cannot be re-run."""
        self._diverged(suffix, logged.raw.sequence, message, logged, "unproduced", ())

    def finish(self, every: tuple[str, ...] = (), produced: tuple[str, ...] = ()) -> None:
        """Note the first logged message the re-run never made: of the ``every`` topics any of them; of
        the ``produced`` topics only those up to the last sequence it made there (a log may end before a
        core's last outputs were recorded)."""
        for suffix in (*every, *produced):
            made = self.produced.get(suffix, set())
            until = max(made, default=0) if suffix in produced else None
            for logged in self.log.ordered(suffix):
                if logged.raw.sequence not in made and (until is None or logged.raw.sequence <= until):
                    self.guard(lambda x: self.unproduced(suffix, x.message, x), logged)
                    break

    def _diverged(self, suffix: str, sequence: int, message: Message, at: Logged, kind: str, fields) -> None:
        self.result.divergent += 1
        if self.result.first is None or _order(at) < self.result.first.order:
            header = getattr(message, "header", None)
            if header is not None and hasattr(header, "episode"):
                episode, stamp = int(header.episode), float(header.stamp)
            else:  # a Foxglove message: its stamp is session time; which episode's, and when in it
                episode, stamp = self._locate(foxglove_stamp(message))
            self.result.first = Divergence(self.name, self.log.key(suffix), int(sequence), episode, stamp,
                                           self.log.since_start(at), kind, fields, _order(at))

    def _locate(self, at: float | None) -> tuple[int, float]:
        """(episode, cell time) of a session time (a message without any stamp: episode 0 at 0 s)."""
        if at is None or not self.log.starts:
            return 0, 0.0
        timeline = SessionTimeline.of_lengths(self.log.episode_seconds, self.log.starts, session_starts(self.log.starts))
        return timeline.locate(at)


def _order(logged: Logged) -> tuple[int, int]:
    return logged.raw.publish_time, logged.position


# -- the cores -------------------------------------------------------------------------------------
def _rerun_perception(log: LoggedSession, checker: _Checker, tick: Callable[[], None]) -> None:
    from capture.cores.perception import PerceptionCore
    from capture.nodes.configs import perception_config

    core = PerceptionCore(perception_config(log.settings))

    def step(logged: Logged) -> None:
        msg, refs = logged.message, log.inputs(logged.message)
        parts = [log.get(k, refs.get(k, 0)) for k in ("camera/color", "camera/depth", "camera/calibration", "tf")]
        if None in parts:
            checker.unproduced("perception/detections", msg, logged)
            return
        episode = msg.header.episode
        if episode not in log.starts:  # lost with a damaged chunk: where the episode starts is unknown
            checker.unproduced("perception/detections", msg, logged)
            return
        if episode != core.episode:
            core.start_episode(episode, log.starts[episode])
        checker.check(core.process(episode, *((p.message, p.raw.sequence) for p in parts)), logged)

    for logged in log.ordered("perception/detections"):
        tick()
        checker.guard(step, logged)
    checker.finish(produced=("perception/obstacle", "perception/poses", "safety"))


def _rerun_twin(log: LoggedSession, checker: _Checker, tick: Callable[[], None]) -> None:
    from capture.cores.twin_update import TwinCore
    from capture.nodes.configs import twin_config

    core = TwinCore(twin_config(log.settings))
    detections = core.config.detections_topic

    def step(logged: Logged) -> None:
        msg, refs = logged.message, log.inputs(logged.message)
        robot = log.get("robot/state", refs.get("robot/state", 0))
        named = {k: log.get(k, refs[k]) for k in (detections, "perception/obstacle") if k in refs}
        if robot is None or None in named.values():
            checker.unproduced("twin/state", msg, logged)
            return
        det, ahead = named.get(detections), named.get("perception/obstacle")
        episode = msg.header.episode
        if episode not in log.starts:  # lost with a damaged chunk: the core cannot be set up for it
            checker.unproduced("twin/state", msg, logged)
            return
        if episode != core.episode:
            core.start_episode(log.starts[episode], episode)
        checker.check(core.update((robot.message, robot.raw.sequence),
                                  (det.message, det.raw.sequence) if det is not None else None,
                                  (ahead.message, ahead.raw.sequence) if ahead is not None else None), logged)

    for logged in log.ordered("twin/state"):
        tick()
        checker.guard(step, logged)
    checker.finish(produced=("twin/scene",))


def _rerun_planner(log: LoggedSession, checker: _Checker, tick: Callable[[], None], changes: dict) -> None:
    from capture.cores.planner import PlannerCore
    from capture.nodes.configs import planner_config

    core = PlannerCore(planner_config(log.settings, **changes))

    def step(logged: Logged) -> None:
        msg, refs = logged.message, log.inputs(logged.message)
        twin, robot = log.get("twin/state", refs.get("twin/state", 0)), log.get("robot/state", refs.get("robot/state", 0))
        if twin is None or robot is None:
            checker.unproduced("planner/decision", msg, logged)
            return
        episode = msg.header.episode
        if episode not in log.starts:
            checker.unproduced("planner/decision", msg, logged)
            return
        if episode != core.episode:
            core.start_episode(log.starts[episode], episode)
        checker.check(core.decide((twin.message, twin.raw.sequence), (robot.message, robot.raw.sequence)), logged)

    for logged in log.ordered("planner/decision"):
        tick()
        checker.guard(step, logged)
    checker.finish(every=("planner/decision", "robot/command"))


PLANT_OUTPUTS = ("robot/state", "tf", "plant/truth", "episode")


@dataclass(frozen=True)
class _PlantCarry:
    """What an episode's plant re-run takes from the episodes before it: the plant's sequence numbers, the
    episode it ran last and whether that one ended, and the session clock after it (ns). Every episode is
    otherwise reset from its seed (the cell is rebuilt), so an episode re-run from the same carry makes the
    same messages in any process."""

    counts: tuple[tuple[str, int], ...]
    episode: int
    done: bool
    clock_ns: int

    @classmethod
    def of(cls, core) -> _PlantCarry:
        from capture.cores.convert import session_clock

        clock = session_clock(core.start_ns, core.state.time) if core.state is not None else core.start_ns
        return cls(tuple(sorted((k, v) for k, v in core.seq.counts.items() if v)), core.episode, core.done, clock)

    def resume(self, core) -> None:
        """Put ``core`` where this carry says (its next ``start_episode`` reads nothing else of the past)."""
        core.seq.counts = dict(self.counts)
        core.episode, core.done, core.start_ns, core.state = self.episode, self.done, self.clock_ns, None


_FRESH = _PlantCarry((), -1, True, 0)  # a new PlantCore's


@dataclass
class _PlantPlan:
    """The logged robot states of each episode (the malformed ones counted as divergences once, here)."""

    states: dict[int, list[Logged]]
    episodes: list[int]
    last_episode: int
    camera: bool

    @classmethod
    def of(cls, log: LoggedSession, checker: _Checker) -> _PlantPlan:
        from capture.nodes.configs import plant_config

        states: dict[int, list[Logged]] = {}
        for logged in log.ordered("robot/state"):
            checker.guard(lambda x: states.setdefault(x.message.header.episode, []).append(x), logged)
        return cls(states, sorted(log.starts), len(log.settings.seeds) - 1, plant_config(log.settings).camera)

    def guess(self, log: LoggedSession, episode: int) -> _PlantCarry | None:
        """The carry the episodes before ``episode`` leave, as the log tells it (its start event and first
        robot state name the sequence numbers and the session clock); None where it cannot tell. Only a
        guess: a re-run that did not leave it is run again from what it did leave."""
        from capture.cores.convert import session_ns

        states = self.states.get(episode)
        if not states:
            return None
        start, n = log.starts[episode], states[0].raw.sequence - 1
        counts = {"episode": start.header.sequence - 1, "robot/state": n, "tf": n, "plant/truth": n}
        if self.camera:  # the first state's frame: the camera counts one frame a tick, all three topics together
            counts.update(dict.fromkeys(("camera/color", "camera/depth", "camera/calibration"),
                                        states[0].message.camera_sequence - 1))
        return _PlantCarry(tuple(sorted((k, v) for k, v in counts.items() if v > 0)), episode - 1, True,
                           session_ns(start.session_start))


def _plant_core(log: LoggedSession):
    from capture.cores.plant import PlantCore
    from capture.nodes.configs import plant_config

    return PlantCore(dataclasses.replace(plant_config(log.settings), render=False))


def _plant_episode(log: LoggedSession, core, checker: _Checker, plan: _PlantPlan, episode: int,
                   tick: Callable[[], None]) -> None:
    """Re-run one episode of the plant from its seed and the commands its logged robot states executed."""
    def step(logged: Logged) -> bool:
        refs = log.inputs(logged.message)
        command = log.get("robot/command", refs["robot/command"]) if "robot/command" in refs else None
        if "robot/command" in refs and command is None:  # it executed a command the log lacks
            checker.unproduced("robot/state", logged.message, logged)
            return False
        checker.check(core.step(command.message if command else None, command.raw.sequence if command else 0), logged)
        return True

    start = log.starts[episode]
    logged_states = plan.states.get(episode, [])
    trigger = logged_states[0] if logged_states else log.get("episode", start.header.sequence)
    # The plant's session clock goes on from the episode before, where that one was re-run to its end;
    # otherwise (the log lacks it, or part of it) the episode is placed where its start event says.
    placed = None if episode == 0 or (core.episode == episode - 1 and core.done) else float(start.session_start)
    checker.check(core.start_episode(episode, int(start.seed), last=episode == plan.last_episode,
                                     session_start=placed), trigger)
    for logged in logged_states[1:]:
        tick()
        if core.done or not checker.guard(step, logged):
            break
    end = log.ends.get(episode)
    if not core.done and end is not None and end.outcome == EpisodeOutcome.EPISODE_OUTCOME_ABORTED:
        checker.check([core.end_event(end.outcome)], log.get("episode", end.header.sequence))


def _rerun_plant(log: LoggedSession, checker: _Checker, tick: Callable[[], None]) -> None:
    core = _plant_core(log)
    plan = _PlantPlan.of(log, checker)
    for episode in plan.episodes:
        _plant_episode(log, core, checker, plan, episode, tick)
    checker.finish(produced=PLANT_OUTPUTS)


def _plant_tasks(log: LoggedSession, plan: _PlantPlan) -> list[tuple[tuple[int, ...], _PlantCarry]]:
    """The plant's episodes cut into runs that can go to separate processes: each starts at an episode
    whose carry the log tells (the first from a new core's), with the episodes after it that it cannot."""
    tasks: list[tuple[list[int], _PlantCarry]] = []
    for episode in plan.episodes:
        carry = _FRESH if not tasks else plan.guess(log, episode)
        if carry is None:
            tasks[-1][0].append(episode)
        else:
            tasks.append(([episode], carry))
    return [(tuple(e), c) for e, c in tasks]


@dataclass
class _PlantPart:
    """One run of episodes: the carry it started from and left, what it checked and which outputs it made."""

    carry_in: _PlantCarry
    carry_out: _PlantCarry
    result: CoreResult
    produced: dict[str, set[int]]


def _run_plant_part(log: LoggedSession, core, plan: _PlantPlan, episodes: tuple[int, ...], carry: _PlantCarry,
                    tick: Callable[[], None], tolerant: bool) -> _PlantPart:
    checker = _Checker("plant", log, _NOT_RESIMULATED, tolerant)
    carry.resume(core)
    for episode in episodes:
        _plant_episode(log, core, checker, plan, episode, tick)
    return _PlantPart(carry, _PlantCarry.of(core), checker.result, checker.produced)


def _merge(into: _Checker, part: _PlantPart) -> None:
    """Add a run's counts and outputs to ``into`` as if it had run there, after what ``into`` has seen."""
    r, p = into.result, part.result
    r.checked += p.checked
    r.divergent += p.divergent
    r.equivalent += p.equivalent
    for k, v in p.max_delta.items():
        r.max_delta[k] = max(v, r.max_delta.get(k, 0.0))
    if p.first is not None and (r.first is None or p.first.order < r.first.order):
        r.first = p.first
    for suffix, made in part.produced.items():
        into.produced.setdefault(suffix, set()).update(made)


# -- the verb ---------------------------------------------------------------------------------------
def _rerun(name: str, log: LoggedSession, changes: dict, tick: Callable[[], None], tolerant: bool = False) -> CoreResult:
    checker = _Checker(name, log, _NOT_RESIMULATED if name == "plant" else frozenset(), tolerant)
    if name == "perception":
        _rerun_perception(log, checker, tick)
    elif name == "twin":
        _rerun_twin(log, checker, tick)
    elif name == "planner":
        _rerun_planner(log, checker, tick, changes)
    else:
        _rerun_plant(log, checker, tick)
    return checker.result


_FORKED: dict = {}  # what forked workers inherit: the loaded log, the plant's plan and the progress counter

# Rough CPU cost of one message per core (this machine, relative): the longest tasks go first.
_COST = {"perception": 15.0, "twin": 1.0, "planner": 1.0, "plant": 2.0}


def _worker(task: tuple) -> CoreResult | _PlantPart:
    """One task in a forked process: a whole core, or a run of the plant's episodes."""
    log, changes, counter = _FORKED["log"], _FORKED["changes"], _FORKED["counter"]
    pending = 0

    def tick() -> None:
        nonlocal pending
        pending += 1
        if pending == 25:
            with counter.get_lock():
                counter.value += pending
            pending = 0

    if task[0] == "plant":
        if "plant_core" not in _FORKED:  # one core a process: start_episode rebuilds its cell anyway
            _FORKED["plant_core"] = _plant_core(log)
        result = _run_plant_part(log, _FORKED["plant_core"], _FORKED["plan"], task[1], task[2], tick,
                                 _FORKED["tolerant"])
    else:
        result = _rerun(task[1], log, changes, tick, _FORKED["tolerant"])
    with counter.get_lock():
        counter.value += pending
    return result


def _tasks(names: list[str], log: LoggedSession, work: dict[str, int], split_plant: bool,
           tolerant: bool) -> tuple[list[tuple], _Checker | None, _PlantPlan | None]:
    """The work of a parallel re-run, longest first: one task per core, and the plant's cut by episode
    (``_plant_tasks``), whose merged checker and plan come back too."""
    tasks = [(_COST[n] * work[n], ("core", n)) for n in names if n != "plant" or not split_plant]
    checker = plan = None
    if split_plant and "plant" in names:
        checker = _Checker("plant", log, _NOT_RESIMULATED, tolerant)
        plan = _PlantPlan.of(log, checker)
        for episodes, carry in _plant_tasks(log, plan):
            states = sum(len(plan.states.get(e, ())) for e in episodes)
            tasks.append((_COST["plant"] * states, ("plant", episodes, carry)))
    tasks.sort(key=lambda t: -t[0])
    return [t for _, t in tasks], checker, plan


def _rerun_parallel(tasks: list[tuple], log: LoggedSession, changes: dict, workers: int, bar, tolerant: bool,
                    plant: _Checker | None, plan: _PlantPlan | None) -> dict[str, CoreResult]:
    """Each core in a process of its own, and the plant's episodes split over processes: they depend only
    on the log, never on each other. Forked, so that the loaded log is shared, not sent. The plant's runs
    are merged in episode order; one that started from a carry its predecessor did not leave (the log
    lied, or an episode before diverged) is run again here from the carry it did leave, so the result is
    the serial re-run's, count for count."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, wait

    ctx = mp.get_context("fork")
    counter = ctx.Value("l", 0)
    _FORKED.update(log=log, changes=changes, counter=counter, tolerant=tolerant, plan=plan)
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {pool.submit(_worker, task): task for task in tasks}
            done_count = 0
            while True:
                done, pending = wait(futures, timeout=0.1)
                bar.update(counter.value - done_count)
                done_count = counter.value
                if not pending:
                    break
            out = {futures[f]: f.result() for f in futures}
    finally:
        _FORKED.clear()
    results = {task[1]: r for task, r in out.items() if task[0] == "core"}
    if plant is not None:
        parts = sorted(((task[1], r) for task, r in out.items() if task[0] == "plant"), key=lambda p: p[0])
        carry, core = _FRESH, None
        for episodes, part in parts:
            if part.carry_in != carry:
                core = core or _plant_core(log)
                part = _run_plant_part(log, core, plan, episodes, carry, bar.update, tolerant)
            _merge(plant, part)
            carry = part.carry_out
        plant.finish(produced=PLANT_OUTPUTS)
        results["plant"] = plant.result
    return results


def verify(path: str, cores: tuple[str, ...] = CORES, changes: dict | None = None, progress: bool = False,
           log: LoggedSession | None = None, workers: int | None = None, tolerant: bool = False,
           split_plant: bool = True) -> VerifyReport:
    """Re-run ``cores`` on the log at ``path`` (``changes``: planner fields to alter, for a test that
    must see a divergence), each in a process of its own up to ``workers`` (default: the CPUs; 1: all
    in this process), the plant's episodes split over those processes too (each episode is reset from
    its seed; the report is the serial one's, count for count). Perception is skipped, with a reason,
    when the log holds no images. ``tolerant``: a message whose bytes differ but whose every field is
    within ``replay.tolerance`` counts as equivalent, not divergent (for a machine that cannot give the
    same bits). ``split_plant=False`` keeps the plant in one process, as before the split (to measure it)."""
    unknown = [c for c in cores if c not in CORES]
    if unknown:
        raise ConfigError(f"unknown cores {unknown}; verify re-runs {', '.join(CORES)}")
    began = time.perf_counter()
    log = log or LoggedSession(path, images="perception" in cores)
    results: dict[str, CoreResult] = {}
    work = {"perception": len(log.topics.get("perception/detections", {})), "twin": len(log.topics.get("twin/state", {})),
            "planner": len(log.topics.get("planner/decision", {})), "plant": len(log.topics.get("robot/state", {}))}
    run = []
    for name in cores:
        if name == "plant" and log.world == "real":
            results[name] = CoreResult(skipped=REAL_WORLD)
        elif name == "perception" and not log.images:
            results[name] = CoreResult(skipped="the log has no camera images (recorded with --skip-images or --ground-truth)")
        elif not work[name]:
            results[name] = CoreResult(skipped=f"the log has no {name} outputs")
        else:
            run.append(name)
    bar = _progress(sum(work[c] for c in run), progress)
    cpus = os.cpu_count() or 1
    split = split_plant and ((workers is None and cpus > 1) or (workers is not None and workers > 1))
    tasks, plant, plan = _tasks(run, log, work, split, tolerant)
    workers = min(len(tasks), cpus) if workers is None else max(1, min(workers, len(tasks)))
    if workers <= 1:
        for name in run:
            results[name] = _rerun(name, log, changes or {}, bar.update, tolerant)
    else:
        results.update(_rerun_parallel(tasks, log, changes or {}, workers, bar, tolerant, plant, plan))
    bar.close()
    results = {name: results[name] for name in cores}
    report = VerifyReport(str(path), results, time.perf_counter() - began, log.cell_seconds,
                          log.warnings() + numerics.compare(log.metadata.get("machine")), bool(log.damage))
    if not report.identical:  # where a divergence may come from
        report.warnings += version_differences(log.metadata.get("versions"))
    return report


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, show: bool):
    if not show:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="msg", desc="verify", leave=False)


#: verify's exit status per verdict (2 stays the CLI's: a bad argument or an unreadable log).
EXIT_CODES = {"identical": 0, "diverged": 1, "equivalent": 3, "damaged": 1, "empty": 1}
#: The verdicts of a batch, worst first: the batch exits with the first one any of its logs has.
BATCH_ORDER = ("diverged", "damaged", "empty", "unreadable", "failed", "equivalent", "identical")


# -- many logs ---------------------------------------------------------------------------------------
def _verify_one(path: str, cores: tuple[str, ...], changes: dict, tolerant: bool) -> VerifyReport:
    return verify(path, cores, changes, workers=1, tolerant=tolerant)  # one process a log: the batch is the parallelism


def verify_logs(paths, cores: tuple[str, ...] = CORES, changes: dict | None = None, *, tolerant: bool = False,
                jobs: int | None = None, ray_address: str | None = None, progress: bool = False,
                on_result=None) -> list:
    """``verify`` every log, each in one process, the logs in parallel over the local cores (``jobs``) or
    on the Ray cluster at ``ray_address`` (``replay.fleet.run_over_logs``): a ``LogResult`` per log in
    input order, whose value is its ``VerifyReport``, or whose error says why it could not be verified
    (not a session log, not MCAP); the other logs go on."""
    from functools import partial

    from replay.fleet import run_over_logs

    unknown = [c for c in cores if c not in CORES]
    if unknown:
        raise ConfigError(f"unknown cores {unknown}; verify re-runs {', '.join(CORES)}")
    job = partial(_verify_one, cores=tuple(cores), changes=dict(changes or {}), tolerant=tolerant)
    return run_over_logs(paths, job, jobs=jobs, ray_address=ray_address, progress=progress, desc="verify",
                         on_result=on_result)


def batch_verdict(result) -> str:
    """A log's verdict in a batch: its report's, or unreadable (a bad log) or failed (a bug) without one."""
    if result.ok:
        return result.value.verdict
    return "failed" if result.unexpected else "unreadable"


def batch_summary(results: list, seconds: float) -> dict:
    """How many logs had each verdict, the logs a second and the batch's exit status: 1 when any log
    diverged (or is damaged or empty), else 2 when any could not be verified, else 3 when any is only
    equivalent, else 0."""
    verdicts = [batch_verdict(r) for r in results]
    counts = {v: verdicts.count(v) for v in BATCH_ORDER}
    worst = next((v for v in BATCH_ORDER if counts[v]), "identical")
    code = {"unreadable": 2, "failed": 2}.get(worst, EXIT_CODES.get(worst, 1))
    return {"logs": len(results), **counts, "seconds": round(seconds, 3),
            "logs_per_s": round(len(results) / seconds, 3) if seconds > 0 else None, "exit": code}


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    text = str(v)
    return text if len(text) <= 60 else text[:57] + "..."


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, (bool, int, float, str)) or v is None:
        return v
    return str(v)

