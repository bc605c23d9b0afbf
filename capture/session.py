"""A live cell session: the recorder, perception, twin, planner and plant, each its own process, on one
Zenoh bus, for N episodes, recorded to MCAP.

The session's own Zenoh router listens on a loopback port and every node, a peer, connects to it; the
router forwards between peers until gossip has linked them directly. Nodes come up in order (recorder, then the others, the plant last, once all
are alive), so nothing is published before it is recorded. Each episode's outcome is printed as the
plant reports it. Ctrl-C aborts the running episode, lets every node publish its counts, and closes the
log; a node that dies is reported with its last words, the rest are stopped, and the recorder keeps
what it has.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

from capture.bus import Bus, BusConfig, free_port
from capture.messages import LOG_FORMAT_VERSION, OUTCOME_NAMES, EpisodeEvent
from capture.nodes.base import SessionSettings
from twincell.errors import ConfigError, TwincellError
from twincell.spec import CellSpec, PlannerParams

__all__ = ["SessionConfig", "run_session", "session_metadata", "package_versions", "version_differences"]

_PACKAGES = ("twincell", "numpy", "sapien", "torch", "stable-baselines3", "gymnasium", "eclipse-zenoh", "mcap",
             "protobuf", "foxglove-schemas-protobuf", "opencv-python", "open3d")


class SessionError(TwincellError):
    """A session could not run or lost a node."""


@dataclass(frozen=True)
class SessionConfig:
    """A session: the cell (``spec``), the planner (``planner``, with ``policy``), the episodes, the
    log, the bus and the clock."""

    spec: CellSpec = field(default_factory=CellSpec)
    planner: PlannerParams = field(default_factory=PlannerParams)
    episodes: int = 1
    seed: int = 0
    record: str = "session.mcap"
    ground_truth: bool = False
    cell: str = "cell0"
    connect: tuple[str, ...] = ()        # a router or another peer to join (other machines' cells)
    port: int = 0                        # the session peer's loopback port (0: any free one)
    policy: str | None = None
    clock: str = "lockstep"
    realtime_priority: int = 10          # realtime: SCHED_FIFO priority of perception, twin, planner (0: none)
    cpu_latency_us: int = 0              # realtime: the CPU wake-up latency they ask the kernel for (-1: none)
    split_size_mb: float | None = None
    split_duration_s: float | None = None
    record_images: bool = True           # False: every topic but the camera's colour and depth (long runs)
    camera_hz: float = 12.0
    width: int = 640
    height: int = 480
    foreign: str | None = None           # an unknown object in the plant's cell (FOREIGN_KINDS) ...
    foreign_steps: tuple[int, int] = (0, 0)  # ... from control step A until step B
    zenoh_config: str | None = None      # a Zenoh configuration file for every bus (docs/bus-security.md)
    robot: str | None = None             # a real cell: KIND:HOST[:PORT[:STATE_PORT]] (jaka:…), no plant
    camera: str = "plant"                # a real cell's frames: "bus" (a networked camera) or "realsense"
    camera_endpoint: str = "tcp/127.0.0.1:7447"  # --camera bus: the camera's Zenoh endpoint (jaka-sim's --listen)
    watchdog: float = 0.5                # a real cell: s without a command before the driver holds the arm
    inject: str | None = None            # a real cell's fault test: "limit@STEP" (SessionSettings.inject)

    def __post_init__(self) -> None:
        if self.robot is None:
            if self.camera != "plant":
                raise ConfigError(f"--camera {self.camera} is a real cell's camera: it needs --robot KIND:HOST")
            return
        from capture.nodes.configs import robot_address

        robot_address(self.robot)  # checked before anything starts
        if not self.planner.joint_speed_cap:
            # The controller's servo limit is below the rated speeds, and the driver's cubic peaks above a step's
            # average: the planner's steps are capped so that no command is refused (docs/jaka-protocol.md).
            from dataclasses import replace

            from capture.robots.jaka.driver import PLANNER_JOINT_SPEED_CAP

            object.__setattr__(self, "planner", replace(self.planner, joint_speed_cap=PLANNER_JOINT_SPEED_CAP))
        if self.ground_truth:
            raise ConfigError("--ground-truth feeds the twin from the plant's true poses, and a real cell has no plant "
                              "(no plant/truth): run --robot without --ground-truth, the twin fed by perception")
        if self.clock != "realtime":
            raise ConfigError(f"a real robot runs on the real clock: --robot needs --clock realtime (the default with "
                              f"--robot), got --clock {self.clock}")
        if self.camera not in ("bus", "realsense"):
            raise ConfigError(f"--robot needs --camera bus (a networked camera, jaka-sim's) or --camera realsense, "
                              f"got {self.camera!r}")
        if self.foreign is not None:
            raise ConfigError("--foreign puts an object into the plant's simulated cell; a real cell's objects are "
                              "real: put one on the table instead")
        if not (isinstance(self.watchdog, (int, float)) and 0.016 <= self.watchdog <= 5):
            raise ConfigError(f"watchdog must be 0.016-5 s without a command, got {self.watchdog!r}")

    @property
    def world(self) -> str:
        return "simulated" if self.robot is None else "real"

    def seeds(self) -> list[int]:
        """Evaluation seeds (never a training seed), as ``twincell eval`` uses them."""
        from learn.evaluate import eval_seeds

        return eval_seeds(self.seed, self.episodes)


def _robot_record(robot: str) -> str:
    """The robot as the settings carry it: every port spelled out (``jaka:HOST:PORT:STATE_PORT``)."""
    from capture.nodes.configs import robot_address

    kind, host, port, state = robot_address(robot)
    return f"{kind}:{host}:{port}:{state}"


def _git_revision() -> str:
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True,
                               text=True, timeout=5).stdout.strip()
        return (rev + ("+dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def package_versions() -> dict[str, str]:
    """The versions of the packages whose code the cores run (a log records them)."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    versions["python"] = sys.version.split()[0]
    return versions


def version_differences(recorded: dict[str, str] | None) -> list[str]:
    """The packages whose version here is not the one a log was recorded with, as sentences: where a
    re-run's divergence may come from (OpenCV 4.12 and 5.1 find other poses in the same frame, for one)."""
    if not recorded:
        return []
    now = package_versions()
    return [f"recorded with {name} {was}, this machine has {now.get(name, 'not installed')}: its results may differ"
            for name, was in sorted(recorded.items()) if now.get(name, "not installed") != was]


def session_metadata(config: SessionConfig, settings: SessionSettings) -> dict[str, dict[str, str]]:
    """The log's metadata records: session config, seeds, package versions, source revision, policy, and
    the machine (CPU and numerics profile) whose nodes computed it."""
    from twincell.numerics import machine

    versions = package_versions()
    policy = {"mode": config.planner.mode}
    if config.planner.mode != "geometry":
        from learn.shipped import shipped_policy

        path = Path(config.policy) if config.policy else shipped_policy(config.spec.task)
        policy.update({"path": str(path), "sha256": _sha256(path)})
    return {
        "session": {"config": json.dumps(settings.to_dict(), sort_keys=True), "log_format": LOG_FORMAT_VERSION,
                    "task": config.spec.task, "obstacle": str(config.spec.obstacle), "motion": config.spec.motion,
                    "episodes": str(config.episodes), "source": settings.source, "clock": settings.clock,
                    "world": settings.world},
        "seeds": {"seed": str(config.seed), "episode_seeds": json.dumps(list(settings.seeds))},
        "versions": versions,
        "source": {"revision": _git_revision()},
        "policy": policy,
        "machine": machine(),
    }


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux for SIGTERM when the parent goes (PR_SET_PDEATHSIG)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
    except OSError:
        pass


class _Node:
    def __init__(self, name: str, argv: list[str], logdir: Path) -> None:
        self.name = name
        self.log_path = logdir / f"{name}.log"
        self._log = open(self.log_path, "w")
        # One thread of OpenMP/BLAS per node: each node is a process of its own on a small machine.
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        # Its own process group (a terminal's Ctrl-C reaches the session, which stops the nodes in
        # order), and SIGTERM when the session dies, so that no node outlives it.
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE if name == "recorder" else self._log,
                                     stderr=self._log, env=env, text=True, start_new_session=True,
                                     preexec_fn=_die_with_parent)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, lines: int = 6) -> str:
        if not self._log.closed:
            self._log.flush()
        text = self.log_path.read_text(errors="replace").strip().splitlines()
        return "\n".join(text[-lines:])

    def signal(self, sig: int) -> None:
        if self.alive():
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout: float) -> int | None:
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        self._log.close()
        return code


def run_session(config: SessionConfig, progress=print, on_running=None) -> dict:
    """Run the session; returns its summary (episodes, recorder counts, log path). ``progress`` gets one
    line per event worth telling a person; ``on_running`` (tests, tools) gets {node: pid} once the plant
    has started."""
    if config.episodes < 1:
        raise ConfigError(f"a session needs at least 1 episode, got {config.episodes}")
    port = config.port or free_port()
    hub = f"tcp/127.0.0.1:{port}"
    real = config.robot is not None
    # A networked camera (jaka-sim's) listens on its own endpoint: the session's router and nodes connect to it.
    connect = (*config.connect, config.camera_endpoint) if real and config.camera == "bus" else tuple(config.connect)
    node_bus = BusConfig(cell=config.cell, connect=(hub, *connect), zenoh_config=config.zenoh_config).to_dict()
    p = config.planner
    # The log's planner record: D_F and the joint speed cap only where they are not the defaults, so that
    # logs of the default planner read as they always have; the zone's floor always (a log without it ran on D_F).
    planner = {"mode": p.mode, "d_t": p.d_t, "d_s": p.d_s, "task_zone": p.task_zone, "zone_floor": p.zone_floor,
               "policy": config.policy,
               **({"d_f": p.d_f} if p.d_f != PlannerParams().d_f else {}),
               **({"joint_speed_cap": p.joint_speed_cap} if p.joint_speed_cap else {})}
    spec = config.spec
    settings = SessionSettings(bus=node_bus, task=spec.task, obstacle=spec.obstacle, motion=spec.motion,
                               episodes=config.episodes, seeds=tuple(config.seeds()),
                               source="truth" if config.ground_truth else "perception", planner=planner,
                               clock=config.clock, realtime_priority=config.realtime_priority,
                               cpu_latency_us=config.cpu_latency_us, max_steps=spec.max_steps, camera_hz=config.camera_hz,
                               width=config.width, height=config.height, foreign=config.foreign,
                               foreign_steps=tuple(config.foreign_steps),
                               **({"robot": _robot_record(config.robot), "camera": config.camera,
                                   "watchdog": config.watchdog, "inject": config.inject} if real else {}))
    from capture.nodes.configs import plant_config

    if not real:
        plant_config(settings)  # the plant's checks (camera rate, foreign object), before any node starts
    driver = "robot" if real else "plant"  # the node that runs the episodes, started last
    record = Path(config.record).resolve()
    record.parent.mkdir(parents=True, exist_ok=True)
    logdir = Path(tempfile.mkdtemp(prefix="twincell-session-"))
    settings_path = logdir / "session.json"
    settings_path.write_text(json.dumps(settings.to_dict(), indent=2))
    meta_path = logdir / "metadata.json"
    meta_path.write_text(json.dumps(session_metadata(config, settings)))
    from twin.robot import write_urdf

    urdf = Path(write_urdf(str(logdir / "jaka_zu3.urdf")))
    bus = Bus(BusConfig(cell=config.cell, mode="router", listen=(hub,), connect=connect,
                        zenoh_config=config.zenoh_config), "session")
    episodes_sub = bus.subscribe("episode")
    py = sys.executable
    nodes: dict[str, _Node] = {}
    outcomes: list[dict] = []
    interrupted = completed = False
    failure: str | None = None
    try:
        rec_argv = [py, "-m", "capture.recorder", "--bus", json.dumps(node_bus), "-o", str(record),
                    "--metadata", str(meta_path), "--attach", str(urdf), "--attach", str(settings_path),
                    "--robot-description", str(urdf)]
        if not config.record_images:
            from capture.messages import TOPICS

            rec_argv += ["--topics", *[t for t in TOPICS if t not in ("camera/color", "camera/depth", "stats")],
                         "stats/**"]
        if config.split_size_mb:
            rec_argv += ["--split-size", str(config.split_size_mb)]
        if config.split_duration_s:
            rec_argv += ["--split-duration", str(config.split_duration_s)]
        nodes["recorder"] = _Node("recorder", rec_argv, logdir)
        _await(bus, nodes, {"recorder"}, 60.0)
        workers = ["twin", "planner"] + ([] if config.ground_truth else ["perception"])
        if real and config.camera == "realsense":
            workers.append("camera")
        for name in workers:
            nodes[name] = _Node(name, [py, "-m", "capture.nodes", name, "--config", str(settings_path)], logdir)
        _await(bus, nodes, set(workers), 120.0)
        nodes[driver] = _Node(driver, [py, "-m", "capture.nodes", driver, "--config", str(settings_path)], logdir)
        if on_running is not None:
            on_running({name: n.proc.pid for name, n in nodes.items()})
        if real:
            progress(f"session: {spec.task} on the real robot {config.robot} (camera {config.camera}), "
                     f"{config.episodes} episode(s), twin fed by perception, the real clock; log {record}")
        else:
            progress(f"session: {spec.task}, obstacle {spec.obstacle} {spec.motion}, {config.episodes} episode(s), "
                     f"twin fed by {'the plant (ground truth)' if config.ground_truth else 'perception'}; log {record}")
        while True:
            sample = episodes_sub.get(timeout=0.2)
            if sample is not None:
                event = bus.decode(sample, EpisodeEvent)
                if event is not None and not event.start:
                    row = {"episode": event.header.episode, "seed": None if event.real_world else event.seed,
                           "outcome": OUTCOME_NAMES.get(event.outcome, "unknown"), "steps": event.steps,
                           "seconds": round(event.duration, 2)}
                    outcomes.append(row)
                    progress(f"episode {row['episode']}: {row['outcome']} after {row['steps']} steps "
                             f"({row['seconds']} s of cell time, " +
                             ("the real world)" if event.real_world else f"seed {row['seed']})"))
                    # A real cell's safety outcome is its session's last episode: a stop is not cleared by software.
                    if event.last and (len(outcomes) == config.episodes or real):
                        completed = True
                        break
            dead = [n for n in nodes.values() if not n.alive() and n.name != "recorder" and n.proc.returncode != 0]
            if dead or not nodes["recorder"].alive():
                who = dead[0] if dead else nodes["recorder"]
                failure = f"node {who.name} died (exit code {who.proc.returncode}); its last words:\n{who.tail()}"
                break
            if sample is None and not nodes[driver].alive():  # (its last events are in by now)
                if len(outcomes) < config.episodes:
                    failure = (f"the {driver} stopped after {len(outcomes)} of {config.episodes} episodes "
                               f"(exit code {nodes[driver].proc.returncode}):\n{nodes[driver].tail()}")
                else:
                    completed = True
                break
    except KeyboardInterrupt:
        interrupted = True
        progress("session: interrupted; stopping the nodes and closing the log")
    finally:
        # Anything but a normal end (Ctrl-C, a dead node, a failed start) stops the workers at once. A
        # second Ctrl-C must not cut the shutdown short: that would leave the recorder running.
        restore = None
        if threading.current_thread() is threading.main_thread():
            restore = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            summary = _shutdown(nodes, not completed or failure is not None, grace=10.0 if real else 30.0)
            if "recorder" in summary["killed"] or summary["nodes"].get("recorder") not in (0, None):
                parts = [record] if record.exists() else sorted(record.parent.glob(f"{record.stem}_*{record.suffix}"))
                notes = [n for n in (_rebuild_if_unfinished(p, progress) for p in parts) if n]
                failure = failure or ("the recorder did not stop cleanly (its stacks are in its log); " +
                                      ("; ".join(notes) if notes else "the log is complete"))
        finally:
            if restore is not None:
                signal.signal(signal.SIGINT, restore)
            episodes_sub.close()
            bus.close()
    summary.update({"log": str(record), "episodes": outcomes, "interrupted": interrupted, "failure": failure,
                    "node_logs": str(logdir)})
    if failure:
        progress(f"session: {failure}")
    return summary


def _await(bus: Bus, nodes: dict[str, _Node], names: set[str], timeout: float) -> None:
    deadline = time.monotonic() + timeout
    missing = set(names)
    while missing and time.monotonic() < deadline:
        for name in list(missing):
            if not nodes[name].alive():
                raise SessionError(f"node {name} exited while starting (code {nodes[name].proc.returncode}):\n"
                                   f"{nodes[name].tail()}")
        missing = bus.wait_for_nodes(missing, timeout=1.0)
    if missing:
        raise SessionError(f"nodes {sorted(missing)} did not come up within {timeout:.0f} s")


def _shutdown(nodes: dict[str, _Node], abort: bool, grace: float = 30.0) -> dict:
    """Stop the workers (they publish their counts), then the recorder; returns the recorder's summary. After a
    normal end the workers finish by themselves; one that has not within ``grace`` s is asked to stop (a real
    cell's robot may end before a final state could be published: a robot that did not start)."""
    workers = [n for name, n in nodes.items() if name != "recorder"]
    if abort:
        for n in workers:
            n.signal(signal.SIGINT)
    killed = []
    deadline = time.monotonic() + grace
    for n in workers:
        if not abort and n.wait(max(0.0, deadline - time.monotonic())) is None:
            n.signal(signal.SIGINT)
        if n.wait(30.0) is None:
            _kill(n)
            killed.append(n.name)
    summary: dict = {"nodes": {n.name: n.proc.returncode for n in workers}, "killed": killed}
    rec = nodes.get("recorder")
    if rec is not None:
        time.sleep(0.5)  # the workers' last messages and counts reach the recorder
        rec.signal(signal.SIGTERM)
        try:
            out, _ = rec.proc.communicate(timeout=60.0)
        except subprocess.TimeoutExpired:
            _kill(rec)
            killed.append("recorder")
            out, _ = rec.proc.communicate()
        summary["nodes"]["recorder"] = rec.proc.returncode
        lines = [line for line in (out or "").splitlines() if line.startswith("{")]
        summary["recorder"] = json.loads(lines[-1]) if lines else None
    return summary


def _kill(node: _Node) -> None:
    """SIGKILL a node that did not stop, after asking it for its threads' stacks (into its log)."""
    node.signal(signal.SIGUSR1)
    time.sleep(1.0)
    node.signal(signal.SIGKILL)
    node.wait(5.0)


def _rebuild_if_unfinished(record: Path, progress) -> str | None:
    """A recorder that had to be killed leaves a log without its summary: rebuild it in place from its
    complete chunks (what ``twincell recover`` does), so that a session never leaves a half-written log."""
    from capture.logfile import LogReader, recover

    try:
        for _ in LogReader(record).messages():
            pass
        return None
    except TwincellError as exc:
        fixed = record.with_name(record.name + ".recovered")
        report = recover(record, fixed)
        os.replace(fixed, record)
        note = (f"the log was not finished ({exc}); rebuilt from its complete chunks: {report.messages} messages "
                f"kept")
        progress(f"session: {note}")
        return note
