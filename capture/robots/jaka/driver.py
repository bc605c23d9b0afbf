"""The JAKA driver: the planner's 20 Hz joint targets in, servo_j at the controller's 8 ms cycle out, the state
stream back, and every way it can go wrong turned into one named safety outcome.

Why this shape: the node that wires it to the bus should stay thin (``command``, ``latest_state``,
``safety_events``, ``close``), and nothing unsafe may depend on the node's timing. So the driver owns:

- the **servo thread**: every 8 ms on an absolute schedule, the setpoint of the current segment, sampled at the
  cycle's nominal time (not the wake-up time, so a late wake-up does not look like a speed spike); a missed cycle
  goes out as one servo_j with stepNum = the cycles it spans. It also runs the watchdog and the state-age check.
- the **segments**: each ``command`` starts a cubic Hermite from the current setpoint (position and velocity) to
  the target over one control period, with the twin's end velocity ((target - previous target) / period,
  ``twin.cell.Cell.step``). After the period the setpoint holds the target.
- the **checks before the wire**: the segment's joint range and exact peak speed (``planning.spline``) against the
  limits; every servo_j's step against the speed limit again. A violation refuses the command (CommandRefused)
  and ends the episode with the outcome ``limit``; nothing is clipped.
- the **reader threads**: the state stream (StreamDecoder -> State, its age) and the replies on the command port
  (matched in order to what was sent; a non-zero errorCode is ``controller_error``).
- **safety**: the first fault wins and ends the run: protective_stop, emergency_stop, controller_error,
  connection_lost, state_stale, watchdog, limit. The servo thread stops sending, the arm is held (servo_move 0
  where the controller still listens), and a ``SafetyEvent`` goes to the queue and the callback. Nothing is ever
  retried or re-enabled: a new episode needs a new driver after a person has looked.
"""

from __future__ import annotations

import math
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from capture.robots.jaka import protocol as P
from capture.robots.jaka.gripper import ToolDoGripper, ToolDoGripperConfig
from planning import zu3
from planning.spline import interpolate_step
from twincell.errors import ConfigError, TwincellError

__all__ = ["DriverConfig", "JakaDriver", "DriverState", "SafetyEvent", "OUTCOMES", "JakaDriverError",
           "JakaConnectionError", "JakaStartupError", "CommandRefused", "DriverHalted", "Segment", "SERVO_SPEED_LIMIT",
           "PLANNER_JOINT_SPEED_CAP", "segment_violation"]

OUTCOMES = ("protective_stop", "emergency_stop", "controller_error", "connection_lost", "state_stale", "watchdog",
            "limit")
"""Every way a run ends other than the node's own close(); the node turns each into a ``safety`` message."""

_SPEED_TOL = 1e-6  # relative slack on speed checks (rounding of the wire's degrees)

SERVO_SPEED_LIMIT = np.minimum(zu3.VELOCITY, math.radians(P.SERVO_JOINT_SPEED_LIMIT_DEG_S))
"""Per joint, rad/s: the Zu3's rated speeds capped at the servo limit of 180 deg/s [SDK-M] 4.7.2."""
PLANNER_JOINT_SPEED_CAP = 0.6 * float(SERVO_SPEED_LIMIT.min())
"""The planner's joint speed cap for a JAKA arm (``PlannerParams.joint_speed_cap``): 1.884 rad/s on every joint.

Why 0.6: each command's cubic runs from the setpoint's position and velocity to the target with the twin's end
velocity. With every step within the cap (from the last target too: ``planning.control.JointMotion``), its peak is
4/3 of the cap when the previous segment had ended (from rest), and at most 5/3 when a command comes while the
previous one still runs and reverses a joint at full speed. 5/3 x 0.6 = 1: the driver's peak-speed check always
passes (0.75, 4/3's bound, does not: 1-6 % of the scripted planner's targets were refused with commands 48-50 ms
apart). Measured with the geometry planner, 3 episodes of each task, commands 45, 50 and 52 ms apart: none refused,
the highest peak 0.94 of the limit (docs/jaka-protocol.md, "A finding for the planner")."""


class JakaDriverError(TwincellError):
    """The driver could not do what it was asked."""


class JakaConnectionError(JakaDriverError):
    """A controller port could not be reached."""


class JakaStartupError(JakaDriverError):
    """The startup sequence (power_on, enable_robot, the move home, servo_move 1) was refused or did not take
    effect. ``outcome`` names the safety outcome when the controller stopped (a protective stop while homing);
    otherwise controller_error."""

    def __init__(self, message: str, outcome: str = "controller_error") -> None:
        super().__init__(message)
        self.outcome = outcome


class DriverHalted(JakaDriverError):
    """A command after the run ended: the arm is held; the outcome says why."""


class CommandRefused(JakaDriverError):
    """A target past a joint limit or a speed limit; it never reached the wire and the run ends (``limit``)."""


@dataclass(frozen=True)
class DriverConfig:
    """Where the controller is and the limits the driver keeps.

    ``watchdog``: no new target for this long (s) holds the arm (0.25 s: five 20 Hz periods); it arms with the
    first command. ``state_timeout``: no state object for this long is ``state_stale`` (it must exceed the
    stream's period: about 30 ms by default on a Zu 5s [NKAWA]). ``reply_timeout``: a command unanswered this long
    is ``connection_lost``. Limits: the Zu3's joint range and rated speeds (planning/zu3.py), the speeds capped at
    the servo limit of 180 deg/s [SDK-M] 4.7.2.
    """

    host: str = "127.0.0.1"
    command_port: int = P.COMMAND_PORT
    state_port: int = P.STATE_PORT
    servo_cycle: float = P.SERVO_CYCLE_S
    control_period: float = zu3.CONTROL_PERIOD
    watchdog: float = 0.25
    state_timeout: float = 0.2
    reply_timeout: float = 1.0
    connect_timeout: float = 2.0
    startup_timeout: float = 3.0
    lower: tuple[float, ...] = tuple(zu3.LOWER)
    upper: tuple[float, ...] = tuple(zu3.UPPER)
    velocity_limit: tuple[float, ...] = tuple(SERVO_SPEED_LIMIT)
    gripper: ToolDoGripperConfig = field(default_factory=ToolDoGripperConfig)
    home: tuple[float, ...] | None = None
    """Joints (rad) the arm is moved to by a controller-planned ``joint_move`` before servo mode, when it is more
    than ``home_tolerance`` away: every run then starts where the planner's policies start theirs (None: from
    wherever the arm is)."""
    home_speed: float = 1.0         # rad/s of the move home (57 deg/s, a third of the servo limit)
    home_accel: float = 2.0         # rad/s^2
    home_tolerance: float = 0.002   # rad on every joint
    segment_end: str = "twin"
    """The velocity each segment ends with: "twin", (target - previous target) / period as ``Cell.step`` does (the
    twin's path; smooth when commands come back to back, an abrupt stop at the target when the next one is late);
    "rest", zero (``interpolate_step``'s default: smooth stops, but a peak of 1.5x the average step speed)."""

    def __post_init__(self) -> None:
        if self.segment_end not in ("twin", "rest"):
            raise ConfigError(f"segment_end must be 'twin' or 'rest', got {self.segment_end!r}")
        units = {**dict.fromkeys(("servo_cycle", "control_period", "watchdog", "state_timeout", "reply_timeout",
                                  "connect_timeout", "startup_timeout"), "s"),
                 "home_speed": "rad/s", "home_accel": "rad/s^2", "home_tolerance": "rad"}
        for name, unit in units.items():
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"DriverConfig.{name} must be a positive number ({unit}), got {value!r}")
        if self.watchdog < 2 * self.servo_cycle:
            raise ConfigError(f"watchdog ({self.watchdog} s) must be at least two servo cycles")
        for name in ("lower", "upper", "velocity_limit"):
            if len(getattr(self, name)) != P.N_JOINTS:
                raise ConfigError(f"DriverConfig.{name} needs {P.N_JOINTS} values, got {getattr(self, name)!r}")
        if not np.all(np.asarray(self.lower) < np.asarray(self.upper)) or not np.all(np.asarray(self.velocity_limit) > 0):
            raise ConfigError("joint limits need lower < upper and speed limits > 0")
        if self.home is not None:
            home = np.asarray(self.home, float)
            if home.shape != (P.N_JOINTS,) or not np.all(np.isfinite(home)):
                raise ConfigError(f"DriverConfig.home needs {P.N_JOINTS} finite joint angles (rad), got {self.home!r}")
            if np.any(home < np.asarray(self.lower)) or np.any(home > np.asarray(self.upper)):
                raise ConfigError(f"DriverConfig.home {self.home!r} is outside the joint limits")


@dataclass(frozen=True)
class SafetyEvent:
    """Why the run ended: ``outcome`` (one of OUTCOMES), a sentence saying what happened and what to check,
    ``time`` (time.monotonic()), and the last state when there was one."""

    outcome: str
    reason: str
    time: float
    state: P.State | None = None


@dataclass(frozen=True)
class DriverState:
    """The latest state object and how old it is, with what the driver itself commands."""

    state: P.State
    received: float  # time.monotonic() at its arrival
    age: float  # s since then, when this was read
    setpoint: tuple[float, ...]  # what the driver sends now (rad)
    gripper_open: bool | None
    halted: str | None  # the outcome, once the run has ended


@dataclass(frozen=True)
class Segment:
    """One control period's path: a cubic Hermite from (q0, v0) at t0 to (q1, v1) at t0 + dt; held at q1 after."""

    t0: float
    dt: float
    q0: np.ndarray
    v0: np.ndarray
    q1: np.ndarray
    v1: np.ndarray

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Setpoint and its velocity at time t (held, at rest, outside the segment's end)."""
        u = t - self.t0
        if u >= self.dt:
            return self.q1.copy(), np.zeros_like(self.q1)
        u = max(u, 0.0)
        dp, dt = self.q1 - self.q0, self.dt
        c = (3.0 * dp - (2.0 * self.v0 + self.v1) * dt) / dt ** 2
        e = (-2.0 * dp + (self.v0 + self.v1) * dt) / dt ** 3
        q = self.q0 + u * (self.v0 + u * (c + u * e))
        v = self.v0 + u * (2.0 * c + 3.0 * u * e)
        return q, v

    @classmethod
    def hold(cls, q: np.ndarray, t0: float) -> "Segment":
        z = np.zeros_like(q)
        return cls(t0, 1e-9, q.copy(), z, q.copy(), z)


def segment_violation(q0: np.ndarray, v0: np.ndarray, q1: np.ndarray, v1: np.ndarray, config: DriverConfig,
                      what: str = "the target") -> str | None:
    """Why the cubic of one command (from setpoint q0, v0 to q1, v1 over a control period) must not be sent: its
    exact peak speed above a joint's limit, or its sampled path out of a joint's range; None when it may.
    Pure, so that a planner's targets can be checked offline exactly as the driver checks them."""
    dt = config.control_period
    vmax, lower, upper = (np.asarray(v, float) for v in (config.velocity_limit, config.lower, config.upper))
    n = max(8, int(math.ceil(dt / config.servo_cycle)) * 4)
    path = interpolate_step(q0, v0, q1, n, dt, v_end=v1, velocity_limit=vmax)
    if path.exceeds_velocity:
        j = int(np.argmax(path.peak_velocity / vmax))
        return (f"the path to {what} needs {path.peak_velocity[j]:.3f} rad/s on joint {j + 1}, above its limit "
                f"{vmax[j]:.3f} rad/s (a cubic from {np.linalg.norm(v0):.3f} rad/s over {dt} s); the planner must "
                f"take smaller steps (PlannerParams.joint_speed_cap, PLANNER_JOINT_SPEED_CAP)")
    low, high = path.q.min(axis=0), path.q.max(axis=0)
    if np.any(low < lower) or np.any(high > upper):
        j = int(np.flatnonzero((low < lower) | (high > upper))[0])
        return (f"the path to {what} leaves joint {j + 1}'s range [{lower[j]}, {upper[j]}] (it reaches "
                f"{low[j]:.4f}..{high[j]:.4f} rad)")
    return None


class JakaDriver:
    """``start()`` connects and runs the startup sequence; then ``command`` at 20 Hz; ``close()`` at the end.

    ``on_safety``: called once, from a driver thread, with the SafetyEvent that ended the run (keep it short: put
    it on a queue, set an event). The same event is in ``safety_events()``. ``on_state``: called from the stream's
    reader with each State and its arrival time (time.monotonic()), for a node that publishes every one.
    """

    def __init__(self, config: DriverConfig | None = None, on_safety: Callable[[SafetyEvent], None] | None = None,
                 on_state: Callable[[P.State, float], None] | None = None) -> None:
        self.config = config or DriverConfig()
        self._on_safety = on_safety
        self._on_state = on_state
        self._lower = np.asarray(self.config.lower, float)
        self._upper = np.asarray(self.config.upper, float)
        self._vmax = np.asarray(self.config.velocity_limit, float)
        self._events: queue.SimpleQueue[SafetyEvent] = queue.SimpleQueue()
        self._lock = threading.Lock()  # segments, outcome, latest state
        self._send_lock = threading.Lock()  # one writer on the command socket; pending in send order
        # A reply's waiter is a queue.Queue: a SimpleQueue's timed get can block for ever after a signal
        # (CPython 3.11; capture.bus.Subscription says how), and Ctrl-C must not hang a request.
        self._pending: deque[tuple[str, float, queue.Queue | None]] = deque()
        self._stop = threading.Event()
        self._halt = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cmd: socket.socket | None = None
        self._state_sock: socket.socket | None = None
        self._state: P.State | None = None
        self._state_at = 0.0
        self._state_event = threading.Event()
        self._segment: Segment | None = None
        self._last_target: np.ndarray | None = None
        self._last_v = np.zeros(P.N_JOINTS)
        self._sent: np.ndarray | None = None
        self._last_command_at: float | None = None
        self.outcome: SafetyEvent | None = None
        self.extra_events: list[SafetyEvent] = []  # faults seen after the first (kept, not delivered)
        self.servo_sent = 0
        self.missed_cycles = 0
        self._gripper = ToolDoGripper(self._send_async, self.config.gripper)
        self._started = False
        self._closed = False

    # -- connection and startup -------------------------------------------------------------------------
    def start(self) -> "JakaDriver":
        """Connect both ports, power on, enable, enter servo mode and start the servo thread.

        The arm's start is the state stream's actual joints; it is held there until the first command."""
        if self._started:
            raise JakaDriverError("this driver was started already; make a new one for a new run")
        self._started = True
        c = self.config
        try:
            self._state_sock = self._connect(c.state_port, "state stream")
            self._cmd = self._connect(c.command_port, "command")
            self._spawn("jaka-driver-state", self._read_state)
            self._spawn("jaka-driver-replies", self._read_replies)
            self._startup()
        except BaseException:
            self._shutdown()
            raise
        self._spawn("jaka-driver-servo", self._servo_loop)
        return self

    def _connect(self, port: int, what: str) -> socket.socket:
        c = self.config
        try:
            s = socket.create_connection((c.host, port), timeout=c.connect_timeout)
        except OSError as error:
            raise JakaConnectionError(
                f"cannot connect to the JAKA controller's {what} port {c.host}:{port} ({error}); check the "
                "controller is on and reachable (ping it), the address and port (commands 10001, state 10000), and "
                "that no other client holds the command port (one client at a time)") from error
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.settimeout(0.1)
        return s

    def _startup(self) -> None:
        c = self.config
        if not self._state_event.wait(c.startup_timeout):
            raise JakaStartupError(f"no state object on {c.host}:{c.state_port} within {c.startup_timeout} s; "
                                   "check the controller's data port (10000) and that its stream is on")
        s = self._state
        if s.emergency_stop:
            raise JakaStartupError("the controller reports an emergency stop: release it, then clear_error, "
                                   "power_on and enable before a run")
        if s.protective_stop:
            raise JakaStartupError(f"the controller is in a protective stop ({s.errcode} {s.errmsg!r}); find its "
                                   "cause, clear_error and enable it before a run (the driver does not clear it)")
        for command in (P.power_on(), P.enable_robot()):
            self._request(command)
        deadline = time.monotonic() + c.startup_timeout
        while not (self._state.enabled and self._state.powered_on):
            if time.monotonic() > deadline:
                raise JakaStartupError(f"the controller accepted power_on and enable_robot but its state did not show "
                                       f"powered and enabled within {c.startup_timeout} s")
            time.sleep(0.01)
        q = np.asarray(self._state.joints_rad, float)
        self._check_range(q, "the arm's start")
        if c.home is not None:
            q = self._home(q)
        now = time.monotonic()
        with self._lock:
            self._segment = Segment.hold(q, now)
            self._last_target, self._sent = q.copy(), q.copy()
        self._request(P.servo_move(True))

    def _home(self, q: np.ndarray) -> np.ndarray:
        """Move the arm home with the controller's own joint_move (not servo mode: the controller plans it) and
        wait until the stream shows it there and in position; the joints it reached. A stop on the way ends the
        start with its outcome; a move that does not arrive in twice its planned time, with controller_error."""
        c = self.config
        home = np.asarray(c.home, float)
        if np.max(np.abs(q - home)) <= c.home_tolerance:
            return q
        distance = float(np.max(np.abs(q - home)))
        planned = distance / c.home_speed + c.home_speed / c.home_accel
        self._request(P.joint_move(home, c.home_speed, c.home_accel))
        deadline = time.monotonic() + 2.0 * planned + 1.0
        while True:
            s = self._state
            if s.emergency_stop or s.protective_stop:
                raise JakaStartupError(
                    f"the controller stopped the move home ({s.errcode} {s.errmsg!r}): "
                    f"{'an emergency stop' if s.emergency_stop else 'a protective stop, a collision or a limit'}; "
                    "check the cell, clear_error and enable before the next run",
                    "emergency_stop" if s.emergency_stop else "protective_stop")
            reached = np.asarray(s.joints_rad, float)
            if s.inpos and np.max(np.abs(reached - home)) <= c.home_tolerance:
                return reached
            if time.monotonic() > deadline:
                raise JakaStartupError(f"the arm did not reach home within {2.0 * planned + 1.0:.1f} s (planned "
                                       f"{planned:.1f} s; {np.max(np.abs(reached - home)):.4f} rad away)")
            self._state_event.clear()
            self._state_event.wait(c.state_timeout)

    def _spawn(self, name: str, target) -> None:
        t = threading.Thread(target=self._guard, args=(target,), name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def _guard(self, target) -> None:
        try:
            target()
        except Exception as error:  # noqa: BLE001 - a driver thread's bug must still hold the arm
            self._fault("controller_error", f"driver thread {threading.current_thread().name} failed: {error!r}")

    # -- the command channel ------------------------------------------------------------------------------
    def _send(self, command: P.Command, waiter: queue.Queue | None) -> None:
        data = P.encode(command)
        with self._send_lock:
            if self._cmd is None:
                raise JakaDriverError("the command connection is closed")
            self._pending.append((command["cmdName"], time.monotonic(), waiter))
            try:
                self._cmd.sendall(data)
            except OSError as error:
                self._pending.pop()
                self._fault("connection_lost", f"sending {command['cmdName']} to the controller failed: {error}")
                raise JakaDriverError(f"sending {command['cmdName']} failed: {error}") from error

    def _send_async(self, command: P.Command) -> None:
        """Send; the reply is checked by the reply reader (an error ends the run as controller_error)."""
        self._send(command, None)

    def _request(self, command: P.Command) -> P.Reply:
        """Send and wait for the reply; JakaStartupError when refused or unanswered."""
        waiter: queue.Queue = queue.Queue()
        self._send(command, waiter)
        try:
            reply = waiter.get(timeout=self.config.reply_timeout)
        except queue.Empty:
            raise JakaStartupError(f"no reply to {command['cmdName']} within {self.config.reply_timeout} s") from None
        if isinstance(reply, BaseException):
            raise JakaStartupError(f"{command['cmdName']} failed: {reply}") from reply
        if not reply.ok:
            raise JakaStartupError(str(P.JakaProtocolError(reply.cmd_name, reply.error_code, reply.error_msg)))
        return reply

    def _read_replies(self) -> None:
        decoder = P.StreamDecoder()
        while not self._stop.is_set():
            try:
                data = self._cmd.recv(65536)
            except (TimeoutError, socket.timeout):
                continue
            except OSError as error:
                if not self._stop.is_set():
                    self._fault("connection_lost", f"the command connection failed: {error}")
                break
            if not data:
                if not self._stop.is_set():
                    c = self.config
                    self._fault("connection_lost", f"the controller closed the command connection {c.host}:"
                                f"{c.command_port}; check the network and whether another client took the port")
                break
            try:
                objects = decoder.feed(data)
            except P.JakaDecodeError as error:
                self._fault("controller_error", f"unreadable reply from the controller: {error}")
                break
            for obj in objects:
                self._on_reply(obj)
        self._fail_waiters(JakaDriverError("the command connection closed"))

    def _on_reply(self, obj: dict) -> None:
        with self._send_lock:
            if not self._pending:
                name = None
            else:
                name, _, waiter = self._pending.popleft()
        if name is None:
            self._fault("controller_error", f"a reply nobody asked for: {obj}")
            return
        try:
            reply = P.parse_reply(obj, expect=name)
        except P.JakaDecodeError as error:
            if waiter is not None:
                waiter.put(error)
            self._fault("controller_error", f"the replies are out of step with the commands: {error}")
            return
        if waiter is not None:
            waiter.put(reply)
        elif not reply.ok and not self._halt.is_set():
            # A servo_j refused because the controller stopped reaches us before the stream shows the stop: give
            # the next state object the chance to name the cause (protective_stop, emergency_stop) first.
            self.wait_state(time.monotonic(), self.config.state_timeout)
            self._fault("controller_error", str(P.JakaProtocolError(reply.cmd_name or name, reply.error_code,
                                                                    reply.error_msg)))

    def _fail_waiters(self, error: BaseException) -> None:
        with self._send_lock:
            pending, self._pending = list(self._pending), deque()
        for _, _, waiter in pending:
            if waiter is not None:
                waiter.put(error)

    # -- the state stream ---------------------------------------------------------------------------------
    def _read_state(self) -> None:
        decoder = P.StreamDecoder()
        c = self.config
        while not self._stop.is_set():
            try:
                data = self._state_sock.recv(65536)
            except (TimeoutError, socket.timeout):
                continue
            except OSError as error:
                if not self._stop.is_set():
                    self._fault("connection_lost", f"the state stream failed: {error}")
                return
            if not data:
                if not self._stop.is_set():
                    self._fault("connection_lost", f"the controller closed the state stream {c.host}:{c.state_port}")
                return
            try:
                objects = decoder.feed(data)
            except P.JakaDecodeError as error:
                objects = list(getattr(error, "decoded", []))
                if decoder.pending == 0 and not objects:
                    self._fault("controller_error", f"the state stream is not JSON objects: {error}")
                    return
            now = time.monotonic()
            for obj in objects:
                try:
                    state = P.parse_state(obj)
                except P.JakaDecodeError as error:
                    self._fault("controller_error", f"unreadable state object: {error}")
                    return
                with self._lock:
                    self._state, self._state_at = state, now
                self._state_event.set()
                self._check_state(state)
                if self._on_state is not None:
                    self._on_state(state, now)

    def _check_state(self, s: P.State) -> None:
        if not self._started or self._halt.is_set() or self._segment is None:
            return  # startup judges the first states itself
        if s.emergency_stop:
            self._fault("emergency_stop", f"the controller reports an emergency stop ({s.errcode} {s.errmsg!r}); "
                        "find why it was pressed before releasing it", s)
        elif s.protective_stop:
            self._fault("protective_stop", f"the controller made a protective stop ({s.errcode} {s.errmsg!r}): a "
                        "collision or a limit; check the cell before clear_error and enable", s)
        elif s.has_error:
            self._fault("controller_error", f"the controller reports error {s.errcode} {s.errmsg!r}", s)
        elif not (s.enabled and s.powered_on):
            self._fault("controller_error", "the controller is no longer powered and enabled", s)

    # -- the servo thread ----------------------------------------------------------------------------------
    def _servo_loop(self) -> None:
        c = self.config
        cycle = c.servo_cycle
        t0 = time.monotonic()
        k_last = 0
        while not self._halt.is_set() and not self._stop.is_set():
            due = t0 + (k_last + 1) * cycle
            delay = due - time.monotonic()
            if delay > 0:
                self._halt.wait(delay)
                if self._halt.is_set():
                    break
            now = time.monotonic()
            k = max(k_last + 1, int((now - t0) / cycle))
            steps = k - k_last
            if steps > 1:
                self.missed_cycles += steps - 1
            k_last = k
            if self._watch(now):
                break
            with self._lock:
                q, _ = self._segment.at(t0 + k * cycle)
                sent = self._sent
            reason = self._step_violation(sent, q, steps)
            if reason is not None:
                self._fault("limit", reason)
                break
            try:
                self._send(P.servo_j(q, False, steps), None)
            except JakaDriverError:
                break
            with self._lock:
                self._sent = q
            self.servo_sent += 1

    def _watch(self, now: float) -> bool:
        """The watchdog, the state's age and the replies' age; True when one ended the run."""
        c = self.config
        with self._lock:
            last_command, state_at = self._last_command_at, self._state_at
        if last_command is not None and now - last_command > c.watchdog:
            self._fault("watchdog", f"no command for {now - last_command:.3f} s (watchdog {c.watchdog} s): the "
                        "planner or its node stalled; the arm is held")
            return True
        if now - state_at > c.state_timeout:
            self._fault("state_stale", f"no state from the controller for {(now - state_at) * 1e3:.0f} ms (limit "
                        f"{c.state_timeout * 1e3:.0f} ms); the arm is held while it cannot be seen")
            return True
        with self._send_lock:
            oldest = self._pending[0][1] if self._pending else None
        if oldest is not None and now - oldest > c.reply_timeout:
            self._fault("connection_lost", f"the controller has not answered for {now - oldest:.2f} s")
            return True
        return False

    def _step_violation(self, sent: np.ndarray, q: np.ndarray, steps: int) -> str | None:
        """Why one servo_j must not go out (a second check of what the segment check passed)."""
        if np.any(q < self._lower) or np.any(q > self._upper):
            j = int(np.flatnonzero((q < self._lower) | (q > self._upper))[0])
            return f"servo setpoint of joint {j + 1} ({q[j]:.4f} rad) is outside [{self._lower[j]}, {self._upper[j]}]"
        speed = np.abs(q - sent) / (steps * self.config.servo_cycle)
        if np.any(speed > self._vmax * (1 + _SPEED_TOL)):
            j = int(np.argmax(speed / self._vmax))
            return f"servo step of joint {j + 1} needs {speed[j]:.3f} rad/s, above its limit {self._vmax[j]:.3f} rad/s"
        return None

    # -- the node's API ---------------------------------------------------------------------------------
    def command(self, joint_targets: Sequence[float], gripper_open: bool, for_step: int | None = None) -> Segment:
        """Reach ``joint_targets`` (rad) one control period from now, through the twin's cubic; set the gripper.

        Refused before the wire (CommandRefused, and the run ends with ``limit``): a target outside the joint
        range, or a segment whose path leaves the range or whose peak speed exceeds a joint's limit.
        DriverHalted after the run has ended. ``for_step`` is the robot state step it answers (kept for the
        node's provenance; the driver does not judge it). Returns the segment that will be sent."""
        if self.outcome is not None or self._halt.is_set():
            raise DriverHalted(f"the run has ended ({self.outcome.outcome if self.outcome else 'closed'}); the arm is "
                               "held and the driver takes no more commands")
        if self._segment is None:
            raise JakaDriverError("start() the driver before commanding it")
        q1 = np.asarray(joint_targets, float)
        if q1.shape != (P.N_JOINTS,) or not np.all(np.isfinite(q1)):
            self._refuse(f"a command needs {P.N_JOINTS} finite joint targets, got {list(joint_targets)}")
        self._check_range(q1, f"the target of step {for_step}", refuse=True)
        now = time.monotonic()
        dt = self.config.control_period
        with self._lock:
            q0, v0 = self._segment.at(now)
            v1 = ((q1 - self._last_target) / dt if self.config.segment_end == "twin"  # as twin.cell.Cell.step
                  else np.zeros(P.N_JOINTS))
        reason = segment_violation(q0, v0, q1, v1, self.config, f"the target of step {for_step}")
        if reason is not None:
            self._refuse(reason)
        segment = Segment(now, dt, q0, v0, q1, v1)
        with self._lock:
            if self._halt.is_set():
                raise DriverHalted(f"the run ended ({self.outcome.outcome if self.outcome else 'closed'})")
            self._segment, self._last_target, self._last_command_at = segment, q1.copy(), now
        try:
            self._gripper.set(bool(gripper_open))
        except JakaDriverError as error:
            raise DriverHalted(f"the gripper command failed: {error}") from error
        return segment

    def _check_range(self, q: np.ndarray, what: str, refuse: bool = False) -> None:
        bad = (q < self._lower) | (q > self._upper)
        if np.any(bad):
            j = int(np.flatnonzero(bad)[0])
            message = (f"{what}: joint {j + 1} at {q[j]:.4f} rad is outside its range "
                       f"[{self._lower[j]}, {self._upper[j]}] rad")
            if refuse:
                self._refuse(message)
            raise JakaStartupError(message + "; move the arm into range (joint_move or the App) first")

    def _refuse(self, reason: str) -> None:
        self._fault("limit", f"refused before the wire: {reason}")
        raise CommandRefused(reason)

    def latest_state(self) -> DriverState | None:
        """The newest state object, its age, the driver's setpoint; None before the first one."""
        with self._lock:
            state, at, segment = self._state, self._state_at, self._segment
        if state is None:
            return None
        now = time.monotonic()
        setpoint = tuple(map(float, segment.at(now)[0])) if segment is not None else state.joints_rad
        return DriverState(state, at, now - at, setpoint, self._gripper.is_open,
                           self.outcome.outcome if self.outcome else None)

    def wait_state(self, newer_than: float, timeout: float) -> DriverState | None:
        """The first state received after ``newer_than`` (time.monotonic()), waiting up to ``timeout``."""
        deadline = time.monotonic() + timeout
        while True:
            s = self.latest_state()
            if s is not None and s.received > newer_than:
                return s
            if time.monotonic() > deadline:
                return None
            time.sleep(0.001)

    def safety_events(self) -> list[SafetyEvent]:
        """The safety events not yet taken (at most one per run: the first fault ends it)."""
        out = []
        while True:
            try:
                out.append(self._events.get_nowait())
            except queue.Empty:
                return out

    @property
    def halted(self) -> bool:
        return self._halt.is_set()

    # -- faults and shutdown -------------------------------------------------------------------------------
    def _fault(self, outcome: str, reason: str, state: P.State | None = None) -> None:
        """The first fault ends the run: no more servo_j, the arm held, one SafetyEvent delivered."""
        event = SafetyEvent(outcome, reason, time.monotonic(), state if state is not None else self._state)
        with self._lock:
            if self.outcome is not None or self._closed:
                self.extra_events.append(event)
                return
            self.outcome = event
            self._halt.set()
        if outcome in ("watchdog", "limit", "state_stale", "controller_error"):
            self._hold()
        elif outcome == "connection_lost":
            self._stop.set()
        self._events.put(event)
        if self._on_safety is not None:
            try:
                self._on_safety(event)
            except Exception:  # noqa: BLE001 - the node's callback must not take the driver down
                pass

    def _hold(self) -> None:
        """Leave servo mode so that the controller holds the arm at its last setpoint (no waiting: this may run on
        the reply reader)."""
        try:
            self._send(P.servo_move(False), None)
        except JakaDriverError:
            pass

    def close(self, timeout: float = 2.0) -> None:
        """End the run: leave servo mode (if the run did not end already), close both sockets, join the threads.
        The robot stays powered and enabled (the next run's startup expects that or does it). Idempotent."""
        if self._closed:
            return
        if self._started and not self._halt.is_set() and self._cmd is not None:
            self._halt.set()
            for t in self._threads:
                if t.name == "jaka-driver-servo":
                    t.join(timeout)
            waiter: queue.Queue = queue.Queue()
            try:
                self._send(P.servo_move(False), waiter)
                waiter.get(timeout=self.config.reply_timeout)
            except (JakaDriverError, queue.Empty):
                pass
        with self._lock:
            self._closed = True
        self._shutdown(timeout)

    def _shutdown(self, timeout: float = 2.0) -> None:
        self._halt.set()
        self._stop.set()
        for s in (self._cmd, self._state_sock):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout)
        with self._send_lock:
            self._cmd = None
        self._fail_waiters(JakaDriverError("the driver closed"))
        self._closed = True

    def __enter__(self) -> "JakaDriver":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
