"""A JAKA controller on loopback: the TCP protocol of ``protocol.py`` in front of the SAPIEN twin's arm.

Why: a session against a real Zu3 is a closed loop over TCP with a controller's timing, limits and faults. This
emulator gives that loop without a robot: its arm is a twin ``Cell`` (the task's objects, the obstacle on its
rail) stepped in real time at the controller's 8 ms servo cycle, and it speaks the protocol as documented in
docs/jaka-protocol.md. Where the document is silent, the behaviour chosen here is marked "emulator's choice"
(listed in docs/jaka-protocol.md, "The emulator").

Threads (all joined by ``stop``):

- ``jaka-physics``: the servo cycle. Every 8 ms on an absolute schedule: fire due faults, advance the
  setpoint (servo_j segments, joint_move profiles), step the cell's physics (4 substeps of 2 ms), publish a
  snapshot. Its lateness against the schedule is measured (``stats``).
- ``jaka-cmd-accept`` and one ``jaka-cmd`` handler for the one command client (a new client replaces the old one
  [TCP]); replies are sent in order, one JSON object each.
- ``jaka-state-accept`` and ``jaka-state``: the state stream, one object every ``state_period`` to each client.
- the camera, when on, is a separate process (``_camera_main``): SAPIEN's picture read-back holds the GIL for
  about 30 ms a frame at 640x480 (measured), which would stall the servo cycle. It renders its own copy of the
  world from snapshots the physics thread sends at 12 Hz and publishes on the bus, as a networked camera would.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from capture.robots.jaka import protocol as P
from capture.robots.jaka.gripper import ToolDoGripperConfig
from planning import zu3
from twincell.errors import ConfigError, TwincellError

__all__ = ["Fault", "FAULT_KINDS", "EmulatorConfig", "JakaEmulator", "EmulatorError", "servo_velocity_limit",
           "ERRCODE_PROTECTIVE", "ERRCODE_ESTOP", "ERRCODE_SOFT_LIMIT", "ERRCODE_SPEED"]

FAULT_KINDS = ("drop-connection", "protective-stop", "estop", "late-state", "error-reply")
LATE_STATE_DEFAULT_S = 1.0

# The state stream's errcode for each stop (emulator's choice: the controller's own codes are not established,
# docs/jaka-protocol.md unknowns 3; the numbers echo the SDK's -20/-21/-22 [SDK-E]).
ERRCODE_PROTECTIVE = "0x14"
ERRCODE_ESTOP = "0x15"
ERRCODE_SOFT_LIMIT = "0x16"
ERRCODE_SPEED = "0x17"

# The one error reply the protocol document's sources captured word for word [NKAWA] check_jkrc.py.
SERVO_J_OUTSIDE = ("-1", "servoj command can only be excuted in servo move mode")
# An unsupported command: the captured reply to emergency_stop_status, which had no cmdName [NKAWA].
UNSUPPORTED = {"errorCode": "1", "errorMsg": "Exception:function call failed"}

_HELD_MIN_WIDTH = 0.005  # twin.cell.HOLD_MIN_WIDTH: closed wider than this, the fingers hold something
_PHYSICS_HZ = 500  # 2 ms substeps: a whole number per 8 ms servo cycle and per 50 ms control period


class EmulatorError(TwincellError):
    """The emulator cannot start (a port in use, a bad fault) or its world failed."""


def servo_velocity_limit() -> np.ndarray:
    """Per-joint speed limit in servo motion (rad/s): the Zu3's rated speeds, capped at the servo limit of
    180 deg/s [SDK-M] 4.7.2."""
    return np.minimum(zu3.VELOCITY, math.radians(P.SERVO_JOINT_SPEED_LIMIT_DEG_S))


@dataclass(frozen=True)
class Fault:
    """A fault on demand: ``kind`` at ``at`` s after servo mode is first entered (on the emulator's servo clock);
    ``duration``: how long the state stream stalls (late-state only)."""

    kind: str
    at: float
    duration: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"unknown fault {self.kind!r}; faults: {', '.join(FAULT_KINDS)} (as KIND@T, "
                              "late-state@T[:D])")
        if not (math.isfinite(self.at) and self.at >= 0):
            raise ConfigError(f"fault {self.kind}: T must be seconds >= 0 after servo mode is entered, got {self.at}")
        if self.kind == "late-state" and not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"late-state needs a stall duration D > 0 s, got {self.duration}")

    @classmethod
    def parse(cls, text: str) -> "Fault":
        """``KIND@T`` or ``late-state@T:D`` (T, D in seconds; T counted from the first servo_move 1)."""
        kind, sep, rest = text.strip().partition("@")
        if not sep:
            raise ConfigError(f"fault {text!r} must be KIND@T (T: s after servo mode is entered), e.g. "
                              f"protective-stop@2.5 or late-state@1:0.5; kinds: {', '.join(FAULT_KINDS)}")
        at_text, _, duration_text = rest.partition(":")
        try:
            at = float(at_text)
            duration = float(duration_text) if duration_text else (LATE_STATE_DEFAULT_S if kind == "late-state" else 0.0)
        except ValueError:
            raise ConfigError(f"fault {text!r}: T (and D) must be numbers of seconds") from None
        if duration_text and kind != "late-state":
            raise ConfigError(f"fault {text!r}: only late-state takes a duration (:D)")
        return cls(kind, at, duration)

    def __str__(self) -> str:
        return f"{self.kind}@{self.at:g}" + (f":{self.duration:g}" if self.kind == "late-state" else "")


@dataclass(frozen=True)
class EmulatorConfig:
    """What the emulated controller and its world are.

    Ports: the controller's 10001 (commands) and 10000 (state) by default; tests use free ports.
    ``state_period``: the state stream's period; about 30 ms was measured on a Zu 5s with the default settings
    [NKAWA], and the stream is configurable [TCP]. ``camera``: render and publish the camera's frames (off by
    default here; ``twincell jaka-sim`` turns it on); ``camera_bus``: where the camera process publishes. ``collision_stop``: the arm touching the obstacle raises a protective stop, as a
    controller's collision detection does [SDK-T].
    """

    host: str = "127.0.0.1"
    command_port: int = P.COMMAND_PORT
    state_port: int = P.STATE_PORT
    state_period: float = 0.03
    servo_cycle: float = P.SERVO_CYCLE_S
    task: str = "pick_place"
    obstacle: str | None = "plate"
    motion: str = "1d"
    seed: int = 0
    camera: bool = False
    camera_hz: float = 12.0
    width: int = 640
    height: int = 480
    depth_noise: bool = True
    camera_bus: Any = None  # capture.bus.BusConfig; Any so that this module needs no Zenoh import
    faults: tuple[Fault, ...] = ()
    collision_stop: bool = True
    gripper: ToolDoGripperConfig = field(default_factory=ToolDoGripperConfig)
    realtime_priority: int = 0
    """SCHED_FIFO priority of the servo cycle, the state stream and the command handler (0: the normal
    scheduler): a controller is a machine of its own; sharing one with a session whose nodes run SCHED_FIFO,
    its cycle would be starved without it. The camera process stays at normal priority."""

    def __post_init__(self) -> None:
        for name in ("command_port", "state_port"):
            port = getattr(self, name)
            if not (isinstance(port, int) and 0 <= port < 65536):
                raise ConfigError(f"{name} must be a TCP port 0-65535 (0: any free one), got {port!r}")
        if self.command_port == self.state_port and self.command_port != 0:
            raise ConfigError(f"command and state ports must differ, both are {self.command_port}")
        if not 0.001 <= self.state_period <= 1.0:
            raise ConfigError(f"state_period must be 1 ms to 1 s, got {self.state_period}")
        if abs(self.servo_cycle * _PHYSICS_HZ - round(self.servo_cycle * _PHYSICS_HZ)) > 1e-9 or self.servo_cycle <= 0:
            raise ConfigError(f"servo_cycle must be a multiple of the {1000 / _PHYSICS_HZ:g} ms physics step, "
                              f"got {self.servo_cycle}")
        if not 0 < self.camera_hz <= 30:
            raise ConfigError(f"camera_hz must be in (0, 30], got {self.camera_hz}")
        if self.camera and self.camera_bus is None:
            raise ConfigError("the emulator's camera publishes on a bus: give camera_bus (a capture.bus.BusConfig) "
                              "or turn the camera off (camera=False, --no-camera)")
        if not 0 <= self.realtime_priority <= 99:
            raise ConfigError(f"realtime_priority must be 0 (off) to 99, got {self.realtime_priority}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        object.__setattr__(self, "faults", tuple(Fault.parse(f) if isinstance(f, str) else f for f in self.faults))

    @property
    def substeps(self) -> int:
        return int(round(self.servo_cycle * _PHYSICS_HZ))

    def cell_config(self, render: bool = False):
        from twin.cell import CellConfig

        return CellConfig(task=self.task, obstacle=self.obstacle, motion=self.motion, physics_hz=_PHYSICS_HZ,
                          exact_distance=False, render=render, width=self.width, height=self.height)


# -- the world ------------------------------------------------------------------------------------------


def _world_cell_class():
    """The twin Cell with one more step size: a servo cycle (imported late: the CLI builds its options without
    SAPIEN)."""
    import sapien

    from twin.cell import Cell

    class WorldCell(Cell):
        """A twin ``Cell`` advanced one servo cycle at a time instead of one 50 ms control period.

        It drives the joints as ``Cell.step`` does (the same drives, obstacle rail and task hooks per physics
        substep) but to setpoints the controller computes: a hook ``Cell.advance(joint_setpoints, finger)`` in
        twin/cell.py would make this subclass unnecessary."""

        def advance(self, q_from: np.ndarray, q_to: np.ndarray, finger: float, substeps: int) -> bool:
            """Ramp the drive targets from q_from to q_to over ``substeps`` physics steps; True when the arm
            started touching the obstacle in them (a collision's rising edge)."""
            touched = False
            for k in range(1, substeps + 1):
                q = q_from + (q_to - q_from) * (k / substeps)
                self._set_targets(np.concatenate([q, [finger, finger]]))
                self._substep += 1
                if self.obstacle is not None:
                    at = self.parked if self.parked is not None else self.motion.position(self.time)
                    self._obstacle_body.set_kinematic_target(sapien.Pose(at))
                self.task.pre_step()
                self.scene.step()
                if self.obstacle is not None:
                    now = self._robot_touches_obstacle()
                    touched |= now and not self._touching
                    self._touching = now
            return touched

        def hold_at(self, q: np.ndarray, finger: float) -> None:
            """Drive targets to q now (brakes: the arm stays where it is)."""
            self._set_targets(np.concatenate([q, [finger, finger]]))

        def qpos_all(self) -> np.ndarray:
            return np.asarray(self.robot.qpos, dtype=float)

        def render_snapshot(self) -> dict:
            """What a renderer needs to draw this world: every articulation's joints, every free body's pose."""
            arts = [(a.name, np.asarray(a.qpos, float).tolist()) for a in self.scene.get_all_articulations()]
            bodies = [(e.name, list(map(float, e.pose.p)), list(map(float, e.pose.q))) for e in self.scene.entities
                      if e.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent) is not None]
            return {"arts": arts, "bodies": bodies, "time": self.time, "wall_ns": time.time_ns()}

        parked: np.ndarray | None = None  # where the obstacle waits between episodes (None: on its motion)

        def park(self) -> None:
            """Between episodes the plate waits at the end of its rail farther from the TCP, as a cell's sequence
            parks its actuator: the arm's move home then does not cross a plate still running its last episode."""
            if self.obstacle is None:
                return
            from twin.obstacle import RAIL

            p = np.asarray(self.obstacle.pose.p, float)
            tcp_y = float(self.link_poses()["gripper_base"][1, 3])
            _, low, high = RAIL["y"]
            p[1] = low if abs(tcp_y - low) > abs(tcp_y - high) else high
            self.parked = p

        def reset(self, seed: int):
            self._touching = False
            self.parked = None
            return super().reset(seed)

    return WorldCell


@dataclass(frozen=True)
class Snapshot:
    """The controller after one servo cycle, as the state stream and the get_* replies report it."""

    time: float  # s on the emulator's servo clock (cycles x 8 ms)
    joints: tuple[float, ...]  # actual, rad
    setpoint: tuple[float, ...]  # commanded, rad
    gripper_width: float
    powered_on: bool
    enabled: bool
    servo_mode: bool
    protective_stop: bool
    emergency_stop: bool
    on_soft_limit: bool
    inpos: bool
    moving: bool
    errcode: str
    errmsg: str
    task_state: int
    tio_dout: tuple[int, ...]
    dout: tuple[int, ...]
    tio_din: tuple[int, ...] = (0,) * 8


class _Controller:
    """The controller's state machine: what each command does, what stops the arm. Guarded by the emulator's lock;
    pure apart from the clock it is handed (``now``, the servo clock)."""

    def __init__(self, config: EmulatorConfig, q0: np.ndarray) -> None:
        self.config = config
        self.limit = servo_velocity_limit()
        self.powered = False
        self.enabled = False
        self.servo = False
        self.pstop = False
        self.estop = False
        self.soft_limit = False
        self.errcode, self.errmsg = "0x0", ""
        self.task_state = 1
        self.setpoint = q0.copy()
        self.last_target = q0.copy()  # the last servo_j target, for its speed check
        self.segment: tuple[np.ndarray, np.ndarray, int, int] | None = None  # from, to, n, k
        self.move = None  # a joint_move: (q0, q1, duration, accel time, started)
        self.tio_dout = [0] * 8
        self.dout = [0] * 136
        self.finger = zu3.FINGER_TRAVEL
        self.servo_epoch: float | None = None  # servo clock at the first servo_move 1: faults count from it
        self.reply_fault = False  # error-reply: the next command's reply carries an error

    # -- stops --------------------------------------------------------------------------------------
    def _halt(self, actual: np.ndarray) -> None:
        """Motion stops where the arm is: the brakes hold the actual joints, no segment, no move."""
        self.segment = self.move = None
        self.servo = False
        self.setpoint = actual.copy()
        self.last_target = actual.copy()

    def protective_stop(self, actual: np.ndarray, errcode: str, errmsg: str, soft_limit: bool = False) -> None:
        """A protective stop: motion stops, the motors are disabled, commands are refused until clear_error and
        enable_robot ([NKAWA] manual.md: after an error the motors often turn off; recovery clear_error then
        enable)."""
        self._halt(actual)
        self.pstop, self.enabled, self.soft_limit = True, False, soft_limit
        self.errcode, self.errmsg = errcode, errmsg
        self.task_state = 3 if self.powered else 1

    def emergency_stop(self, actual: np.ndarray) -> None:
        """E-stop: motor power cut (powered_on 0), motion stopped; stays until released and powered on again."""
        self._halt(actual)
        self.estop, self.enabled, self.powered = True, False, False
        self.errcode, self.errmsg = ERRCODE_ESTOP, "emergency stop pressed"
        self.task_state = 1

    # -- commands -----------------------------------------------------------------------------------
    def handle(self, command: Mapping[str, Any], actual: np.ndarray, now: float) -> dict[str, Any]:
        """The reply object to one command (and its effect on the controller)."""
        name = command["cmdName"]
        if self.reply_fault:
            self.reply_fault = False
            return {"errorCode": "2", "errorMsg": f"call {name} failed (emulated fault error-reply)", "cmdName": name}
        handler = getattr(self, "_cmd_" + name, None)
        if handler is None:
            return dict(UNSUPPORTED)
        try:
            out = handler(command, actual, now)
        except P.JakaDecodeError as error:
            return P.reply(name, "-2", f"invalid parameter: {error}").to_protocol()
        return (out if out is not None else P.reply(name)).to_protocol()

    def _refused(self, name: str, need_enabled: bool = True, need_powered: bool = True) -> P.Reply | None:
        """Why a motion command cannot run now (error codes: the SDK's numbers [SDK-E], emulator's choice)."""
        if self.estop:
            return P.reply(name, "-21", "emergency stop: release it, clear_error, power_on, enable_robot")
        if self.pstop:
            return P.reply(name, "-20", "protective stop: clear_error, then enable_robot")
        if need_powered and not self.powered:
            return P.reply(name, "-6", "robot is not powered on")
        if need_enabled and not self.enabled:
            return P.reply(name, "-7", "robot is not enabled")
        return None

    def _cmd_power_on(self, c, actual, now):
        if self.estop:
            return P.reply("power_on", "-21", "emergency stop is pressed")
        self.powered = True
        self.task_state = max(self.task_state, 2)
        return None

    def _cmd_power_off(self, c, actual, now):
        if self.enabled:
            return P.reply("power_off", "-9", "disable the robot before powering off")
        self.powered, self.task_state = False, 1
        return None

    def _cmd_enable_robot(self, c, actual, now):
        refused = self._refused("enable_robot", need_enabled=False)
        if refused:
            return refused
        self.enabled, self.task_state = True, 4
        self.setpoint, self.last_target = actual.copy(), actual.copy()
        return None

    def _cmd_disable_robot(self, c, actual, now):
        self._halt(actual)
        self.enabled = False
        self.task_state = 3 if self.powered else 1
        return None

    def _cmd_servo_move(self, c, actual, now):
        enter = P.decode_servo_move(c)
        if enter:
            refused = self._refused("servo_move")
            if refused:
                return refused
            if self.move is not None:
                return P.reply("servo_move", "-10", "a joint_move is running")
            self.servo = True
            self.segment = None
            self.last_target = self.setpoint.copy()
            if self.servo_epoch is None:
                self.servo_epoch = now
        else:
            self.servo = False
            self.last_target = self.setpoint.copy()
        return None

    def _cmd_servo_j(self, c, actual, now):
        if not self.servo:
            return P.reply("servo_j", *SERVO_J_OUTSIDE)
        refused = self._refused("servo_j")
        if refused:
            return refused
        s = P.decode_servo_j(c)
        target = np.asarray(s.joints_rad) + (self.last_target if s.relative else 0.0)
        # The reply only says "received" [TCP]; a target past a limit shows as a protective stop in the stream.
        if np.any(target < zu3.LOWER) or np.any(target > zu3.UPPER):
            j = int(np.flatnonzero((target < zu3.LOWER) | (target > zu3.UPPER))[0])
            self.protective_stop(actual, ERRCODE_SOFT_LIMIT, f"joint {j + 1} target {math.degrees(target[j]):.2f} deg "
                                 "is past its soft limit", soft_limit=True)
            return None
        speed = np.abs(target - self.last_target) / (s.step_num * self.config.servo_cycle)
        if np.any(speed > self.limit * (1 + 1e-6) + 1e-9):
            j = int(np.argmax(speed / self.limit))
            self.protective_stop(actual, ERRCODE_SPEED, f"joint {j + 1} servo speed {math.degrees(speed[j]):.1f} deg/s "
                                 f"exceeds {math.degrees(self.limit[j]):.1f} deg/s")
            return None
        # The latest target replaces the segment in progress (emulator's choice: "it may be sent more often" on a
        # poor network [NKAWA] suggests the newest wins); it is reached over stepNum cycles [SDK-H].
        self.segment = (self.setpoint.copy(), target, s.step_num, 0)
        self.last_target = target
        return None

    def _cmd_joint_move(self, c, actual, now):
        refused = self._refused("joint_move")
        if refused:
            return refused
        if self.servo:  # joint_move cannot be used in servo mode [SDK-M] section 2
            return P.reply("joint_move", "2", "call joint_move failed")
        m = P.decode_joint_move(c)
        target = np.asarray(m.joints_rad) + (self.setpoint if m.relative else 0.0)
        if np.any(target < zu3.LOWER) or np.any(target > zu3.UPPER):
            return P.reply("joint_move", "2", "call joint_move failed")  # as captured for an unreachable target [NKAWA]
        self.move = _profile(self.setpoint, target, min(m.speed_rad_s, float(self.limit.min())), m.accel_rad_s2, now)
        return None

    def _cmd_stop_program(self, c, actual, now):
        self.move = None
        self.segment = None
        self.last_target = self.setpoint.copy()
        return None

    def _cmd_clear_error(self, c, actual, now):
        self.pstop = self.soft_limit = False
        if self.estop:
            return None  # an e-stop stays until it is released
        self.errcode, self.errmsg = "0x0", ""
        return None

    def _cmd_get_joint_pos(self, c, actual, now):
        return P.reply("get_joint_pos", joint_pos=list(P.rad_to_deg(actual)))

    def _cmd_get_tcp_pos(self, c, actual, now):
        return P.reply("get_tcp_pos", tcp_pos=list(P.pose_to_protocol(_tcp_vec(actual))))

    def _cmd_get_robot_state(self, c, actual, now):
        return P.reply("get_robot_state", enable="robot_enabled" if self.enabled else "robot_disabled",
                       power="powered_on" if self.powered else "powered_off")

    def _cmd_protective_stop_status(self, c, actual, now):
        return P.reply("protective_stop_status", protective_stop=int(self.pstop))

    def _cmd_is_in_servomove(self, c, actual, now):
        return P.reply("is_in_servomove", in_servomove=self.servo)

    def _cmd_set_digital_output(self, c, actual, now):
        io_type, index, value = c.get("type"), c.get("index"), c.get("value")
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (io_type, index, value)) or value not in (0, 1):
            raise P.JakaDecodeError(f"set_digital_output needs integer type, index and value 0/1; got {dict(c)}")
        bank = {P.IO_CABINET: self.dout, P.IO_TOOL: self.tio_dout}.get(io_type)
        if bank is None or not 0 <= index < len(bank):
            return P.reply("set_digital_output", "-2", f"no digital output type {io_type} index {index}")
        bank[index] = value
        g = self.config.gripper
        if io_type == g.io_type and index == g.index:
            self.finger = 0.0 if bool(value) == g.close_value else zu3.FINGER_TRAVEL
        return None

    def _cmd_set_tio_vout_param(self, c, actual, now):
        return None

    # -- one servo cycle ------------------------------------------------------------------------------
    def next_setpoint(self, now: float) -> np.ndarray:
        """The setpoint at the end of this cycle: the servo segment's next step, the joint_move's profile, or held."""
        if self.segment is not None:
            q_from, q_to, n, k = self.segment
            k += 1
            self.setpoint = q_to.copy() if k >= n else q_from + (q_to - q_from) * (k / n)
            self.segment = None if k >= n else (q_from, q_to, n, k)
        elif self.move is not None:
            q, done = self.move(now)
            self.setpoint = q
            if done:
                self.move = None
        return self.setpoint

    def snapshot(self, now: float, actual: np.ndarray, width: float) -> Snapshot:
        moving = self.segment is not None or self.move is not None
        inpos = not moving and bool(np.all(np.abs(actual - self.setpoint) < math.radians(0.05)))
        din = [0] * 8
        g = self.config.gripper
        if g.held_input is not None and self.finger == 0.0 and width > _HELD_MIN_WIDTH:
            din[g.held_input] = 1  # closed on something: the gripper's "object held" output (emulator's choice)
        return Snapshot(now, tuple(map(float, actual)), tuple(map(float, self.setpoint)), width, self.powered,
                        self.enabled, self.servo, self.pstop, self.estop, self.soft_limit, inpos, moving, self.errcode,
                        self.errmsg, self.task_state, tuple(self.tio_dout), tuple(self.dout), tuple(din))


def _profile(q0: np.ndarray, q1: np.ndarray, speed: float, accel: float, start: float):
    """A synchronised trapezoidal joint move (all joints arrive together), as a function of the servo clock."""
    d = q1 - q0
    dist = float(np.abs(d).max())
    accel = max(accel, 1e-6)
    t_acc = min(speed / accel, math.sqrt(dist / accel)) if dist > 0 else 0.0
    v = accel * t_acc
    t_total = 2 * t_acc + ((dist - accel * t_acc ** 2) / v if v > 0 else 0.0)

    def at(now: float) -> tuple[np.ndarray, bool]:
        t = now - start
        if dist == 0 or t >= t_total:
            return q1.copy(), True
        if t < t_acc:
            s = 0.5 * accel * t * t
        elif t < t_total - t_acc:
            s = 0.5 * accel * t_acc ** 2 + v * (t - t_acc)
        else:
            r = t_total - t
            s = dist - 0.5 * accel * r * r
        return q0 + d * (s / dist), False

    return at


def _tcp_vec(q: Sequence[float]) -> tuple[float, ...]:
    """TCP [x, y, z, rx, ry, rz] (m, rad) from the joints by the project's FK; the angles are URDF rpy
    (emulator's choice: the controller's Euler convention is not established, docs/jaka-protocol.md unknowns 8)."""
    from planning.kinematics import tcp_pose
    from planning.transforms import matrix_to_rpy

    t = tcp_pose(np.asarray(q, float))
    return tuple(map(float, t[:3, 3])) + tuple(map(float, matrix_to_rpy(t[:3, :3])))


def state_object(snap: Snapshot) -> dict[str, Any]:
    """The state stream's object of a snapshot, ``len`` first, as on port 10000 (fields: docs/jaka-protocol.md)."""
    tcp = _tcp_vec(snap.joints)
    state = P.State(
        joints_rad=snap.joints, tcp_pose=tcp, errcode=snap.errcode, errmsg=snap.errmsg, enabled=snap.enabled,
        powered_on=snap.powered_on, protective_stop=snap.protective_stop, emergency_stop=snap.emergency_stop,
        inpos=snap.inpos, commanded_joints_rad=snap.setpoint, commanded_tcp_pose=_tcp_vec(snap.setpoint),
        paused=False, on_soft_limit=snap.on_soft_limit, task_state=snap.task_state, interp_state=3 if snap.moving else 0,
        tio_din=snap.tio_din, tio_dout=snap.tio_dout,
        raw={"task_mode": 2 if snap.servo_mode else 0, "motion_mode": 0, "homed": [1] * 6, "rapidrate": 1.0,
             "current_tool_id": 0, "current_user_id": 0, "drag_status": False, "din": [0] * 136,
             "dout": list(snap.dout), "ain": [0.0] * 64, "aout": [0.0] * 64, "curr_tcp_trans_vel": 0.0,
             "tio_ain": [0.0, 0.0], "tio_key": [0, 0, 0]},
    )
    return {"len": 0, **state.to_protocol()}


def encode_state(obj: dict[str, Any]) -> bytes:
    """Compact JSON with ``len`` the object's own byte length (emulator's choice: [ARMCTL] only says
    "length of the data packet")."""
    n = 0
    while True:
        obj["len"] = n
        data = json.dumps(obj, separators=(",", ":")).encode()
        if len(data) == n:
            return data
        n = len(data)


# -- the emulator -----------------------------------------------------------------------------------------


class JakaEmulator:
    """The emulated controller: ``start()`` binds and runs, ``stop()`` ends every thread and closes every socket.

    ``command_port``/``state_port`` are the bound ports (useful with port 0). ``received`` holds every command
    that reached the controller, with the servo clock and ``time.monotonic()`` at its arrival (tests read it
    to check what was on the wire)."""

    def __init__(self, config: EmulatorConfig) -> None:
        self.config = config
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._cmd_client: socket.socket | None = None
        self._state_clients: list[socket.socket] = []
        self._clients_lock = threading.Lock()
        self.received: deque[tuple[float, float, dict]] = deque(maxlen=200_000)
        self.command_port = self.state_port = 0
        self._cycles = 0
        self._lateness: deque[float] = deque(maxlen=100_000)
        self._overruns = 0
        self._state_sent = 0
        self._state_times: deque[float] = deque(maxlen=100_000)
        self._stall_until = -1.0
        self._faults_due = sorted(config.faults, key=lambda f: f.at)
        self.fired: list[tuple[float, str]] = []
        self.worlds: list[tuple[float, int]] = []  # (servo clock, seed) of each episode's world (servo_move 1)
        self._camera = None
        self._started = False
        self.cell = None
        self.ctl: _Controller | None = None
        self._snapshot: Snapshot | None = None
        self.error: BaseException | None = None

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> "JakaEmulator":
        if self._started:
            raise EmulatorError("this emulator was started already; make a new one")
        self._started = True
        c = self.config
        self.cell = _world_cell_class()(c.cell_config(render=False))
        state = self.cell.reset(c.seed)
        self.ctl = _Controller(c, np.asarray(state.qpos, float))
        self._snapshot = self.ctl.snapshot(0.0, np.asarray(state.qpos, float), state.gripper_width)
        try:
            cmd = self._listen(c.command_port, "command")
            st = self._listen(c.state_port, "state")
        except BaseException:
            self._close_listeners()
            raise
        self.command_port, self.state_port = cmd.getsockname()[1], st.getsockname()[1]
        if c.camera:
            self._camera = _CameraProcess(c, self.cell.render_snapshot())
        for name, target in (("jaka-physics", self._physics_loop), ("jaka-cmd-accept", self._accept_commands),
                             ("jaka-state-accept", self._accept_state), ("jaka-state", self._state_loop)):
            self._spawn(name, target)
        return self

    def _listen(self, port: int, what: str) -> socket.socket:
        try:
            s = socket.create_server((self.config.host, port))
        except OSError as error:
            raise EmulatorError(f"cannot listen for the {what} port on {self.config.host}:{port}: {error}; "
                                "is another emulator or controller client using it? pick another port") from error
        s.settimeout(0.1)
        self._listeners.append(s)
        return s

    def _spawn(self, name: str, target, *args) -> None:
        t = threading.Thread(target=self._guard, args=(target, *args), name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def _guard(self, target, *args) -> None:
        """A thread's body; an unexpected error stops the emulator (and is kept in ``error``) instead of dying
        silently."""
        if self.config.realtime_priority:
            try:  # this thread only (Linux schedules threads): the camera process is not affected
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.config.realtime_priority))
            except (AttributeError, OSError):
                pass  # without CAP_SYS_NICE: the normal scheduler
        try:
            target(*args)
        except BaseException as error:  # noqa: BLE001 - reported through .error and stop()
            if not self._stop.is_set():
                self.error = error
                self._stop.set()

    def stop(self, timeout: float = 5.0) -> None:
        """End every thread, close every socket and the camera process. Idempotent."""
        self._stop.set()
        self._drop_clients()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout)
        self._close_listeners()
        if self._camera is not None:
            self._camera.close()
            self._camera = None

    def serve_forever(self) -> None:
        """start() (if not yet), then run until stop() or Ctrl-C; stops cleanly either way."""
        if not self._started:
            self.start()
        try:
            while not self._stop.wait(0.2):
                pass
        finally:
            self.stop()
        if self.error is not None:
            raise EmulatorError(f"the emulator stopped on an error: {self.error!r}") from self.error

    def __enter__(self) -> "JakaEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _close_listeners(self) -> None:
        for s in self._listeners:
            try:
                s.close()
            except OSError:
                pass
        self._listeners.clear()

    def _drop_clients(self) -> None:
        with self._clients_lock:
            clients = [self._cmd_client, *self._state_clients]
            self._cmd_client = None
            self._state_clients = []
        for s in clients:
            if s is not None:
                _close(s)

    # -- what tests and the CLI read -------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self._started and not self._stop.is_set()

    def snapshot(self) -> Snapshot:
        """The controller after the last servo cycle."""
        return self._snapshot

    def joints(self) -> np.ndarray:
        return np.asarray(self._snapshot.joints)

    def servo_targets(self) -> list[np.ndarray]:
        """Every servo_j target that reached the controller (rad, absolute or relative as sent)."""
        return [np.radians(c["jointPosition"]) for _, _, c in list(self.received) if c.get("cmdName") == "servo_j"]

    def press_estop(self) -> None:
        with self._lock:
            self.ctl.emergency_stop(self.joints())

    def release_estop(self) -> None:
        """Release the e-stop button: power_on, clear_error and enable_robot are then accepted again."""
        with self._lock:
            self.ctl.estop = False

    def reset_stats(self) -> None:
        """Start measuring the cycle's lateness and the stream's period afresh (e.g. after a camera's start-up)."""
        self._lateness.clear()
        self._state_times.clear()
        self._overruns = 0

    def stats(self) -> dict[str, Any]:
        """The servo cycle's lateness against its schedule and the state stream's measured period."""
        late = np.asarray(self._lateness, float)
        sent = np.diff(np.asarray(self._state_times, float))
        pct = (lambda a, p: float(np.percentile(a, p)) if len(a) else math.nan)
        return {"cycles": self._cycles, "overruns": self._overruns,
                "cycle_late_p50_ms": pct(late, 50) * 1e3, "cycle_late_p99_ms": pct(late, 99) * 1e3,
                "cycle_late_max_ms": float(late.max()) * 1e3 if len(late) else math.nan,
                "state_sent": self._state_sent, "state_period_mean_ms": float(sent.mean()) * 1e3 if len(sent) else math.nan,
                "state_period_p99_ms": pct(sent, 99) * 1e3,
                "camera_frames": self._camera.frames if self._camera is not None else 0,
                "camera_skipped": self._camera.skipped if self._camera is not None else 0}

    # -- the servo cycle --------------------------------------------------------------------------------
    def _physics_loop(self) -> None:
        c, cell, ctl = self.config, self.cell, self.ctl
        cycle = c.servo_cycle
        camera_period = 1.0 / c.camera_hz
        next_frame = 0.0
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            due = t0 + k * cycle
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
                now = time.monotonic()
            if now - due > 4 * cycle:  # fell behind by more than 4 cycles: resynchronise, do not sprint
                self._overruns += 1
                t0, k = now - k * cycle, k
                due = now
            self._lateness.append(now - due)
            sim = (self._cycles + 1) * cycle
            with self._lock:
                actual = cell.qpos_all()[:6]
                self._fire_faults(sim, actual)
                q_from = ctl.setpoint.copy()
                q_to = ctl.next_setpoint(sim)
                touched = cell.advance(q_from, q_to, ctl.finger, c.substeps)
                full = cell.qpos_all()
                actual = full[:6]
                if touched and c.collision_stop and (ctl.enabled or ctl.servo):
                    ctl.protective_stop(actual, ERRCODE_PROTECTIVE, "collision detected: the arm touched the obstacle")
                if not ctl.enabled:
                    cell.hold_at(ctl.setpoint, ctl.finger)
                self._snapshot = ctl.snapshot(sim, actual, float(full[6] + full[7]))
                self._cycles += 1
                if self._camera is not None and sim + 1e-9 >= next_frame:
                    self._camera.offer(cell.render_snapshot())
                    next_frame += camera_period
            k += 1

    def _new_world(self, now: float) -> None:
        """An episode starts (servo mode entered): the world is laid out afresh from the next seed of the
        emulator's sequence (``seed`` + k for the k-th entry, from 0), as a person resets the cell's objects
        between two runs; the obstacle's motion starts again. The arm is the robot, not the world: it stays where
        it is, its gripper as it was, so that the driver's setpoint (read before servo_move 1) still holds it.
        No protocol extension: the client cannot tell, and a real cell's world has no seed either (emulator's
        choice, docs/jaka-protocol.md)."""
        seed = self.config.seed + len(self.worlds)
        held = self.cell.qpos_all()
        self.cell.reset(seed)
        self.cell.robot.set_qpos(held)
        self.cell.robot.set_qvel(np.zeros_like(held))
        self.cell.hold_at(held[:6], self.ctl.finger)
        self.worlds.append((now, seed))
        if self._camera is not None:
            self._camera.reset(seed)

    def _fire_faults(self, sim: float, actual: np.ndarray) -> None:
        ctl = self.ctl
        while self._faults_due and ctl.servo_epoch is not None and sim - ctl.servo_epoch >= self._faults_due[0].at:
            fault = self._faults_due.pop(0)
            self.fired.append((sim, str(fault)))
            if fault.kind == "protective-stop":
                ctl.protective_stop(actual, ERRCODE_PROTECTIVE, f"protective stop (emulated fault {fault})")
            elif fault.kind == "estop":
                ctl.emergency_stop(actual)
            elif fault.kind == "late-state":
                self._stall_until = time.monotonic() + fault.duration
            elif fault.kind == "error-reply":
                ctl.reply_fault = True
            elif fault.kind == "drop-connection":
                self._drop_clients()
                ctl.servo, ctl.segment = False, None  # the connection is gone: the arm holds

    # -- the command port ------------------------------------------------------------------------------
    def _accept(self, listener: socket.socket, timeout: float, take: Callable[[socket.socket], None]) -> None:
        """Accept clients on ``listener`` until stopped; each one (no Nagle, ``timeout`` s reads) to ``take``."""
        while not self._stop.is_set():
            try:
                conn, _ = listener.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(timeout)
            take(conn)

    def _accept_commands(self) -> None:
        def take(conn: socket.socket) -> None:
            with self._clients_lock:
                old, self._cmd_client = self._cmd_client, conn  # one client; a later one replaces it [TCP]
            if old is not None:
                _close(old)
            self._spawn("jaka-cmd", self._serve_commands, conn)  # joined by stop() through self._threads

        self._accept(self._listeners[0], 0.1, take)

    def _serve_commands(self, conn: socket.socket) -> None:
        decoder = P.StreamDecoder()
        try:
            while not self._stop.is_set():
                try:
                    data = conn.recv(65536)
                except (TimeoutError, socket.timeout):
                    continue
                except OSError:
                    break
                if not data:
                    break
                arrived = time.monotonic()
                try:
                    objects = decoder.feed(data)
                except P.JakaDecodeError as error:
                    objects = list(getattr(error, "decoded", []))
                    self._send(conn, {"errorCode": "-2", "errorMsg": f"invalid command: {error}"})
                for obj in objects:
                    self._send(conn, self._dispatch(obj, arrived))
        finally:
            _close(conn)
            with self._clients_lock:
                mine = self._cmd_client is conn
                if mine:
                    self._cmd_client = None
            if mine:
                with self._lock:  # the client is gone: the arm holds (emulator's choice, unknowns 10)
                    self.ctl.servo, self.ctl.segment = False, None

    def _dispatch(self, obj: dict, arrived: float) -> dict:
        if not isinstance(obj.get("cmdName"), str):
            return {"errorCode": "-2", "errorMsg": "a command needs a string cmdName"}
        with self._lock:
            now = self._cycles * self.config.servo_cycle
            self.received.append((now, arrived, obj))
            entering = obj.get("cmdName") == "servo_move" and obj.get("relFlag") == 1 and not self.ctl.servo
            leaving = obj.get("cmdName") == "servo_move" and obj.get("relFlag") == 0 and self.ctl.servo
            reply = self.ctl.handle(obj, self.joints(), now)
            if entering and self.ctl.servo:
                self._new_world(now)
            elif leaving and not self.ctl.servo:
                self.cell.park()  # an episode's end: the plate waits at its rail's end for the next world
            last = self._snapshot  # the flags change now; the joints with the next cycle
            self._snapshot = self.ctl.snapshot(last.time, np.asarray(last.joints), last.gripper_width)
            return reply

    @staticmethod
    def _send(conn: socket.socket, obj: dict) -> None:
        try:
            conn.sendall(json.dumps(obj, separators=(",", ":")).encode())
        except OSError:
            pass  # the reader side sees the connection go

    # -- the state port ----------------------------------------------------------------------------------
    def _accept_state(self) -> None:
        def take(conn: socket.socket) -> None:
            with self._clients_lock:
                self._state_clients.append(conn)

        self._accept(self._listeners[1], 0.5, take)

    def _state_loop(self) -> None:
        period = self.config.state_period
        t0, k = time.monotonic(), 0
        while not self._stop.is_set():
            k += 1
            due = t0 + k * period
            delay = due - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            elif delay < -4 * period:
                t0, k = time.monotonic(), 0
            now = time.monotonic()
            if now < self._stall_until:
                continue
            with self._clients_lock:
                clients = list(self._state_clients)
            if not clients:
                continue
            data = encode_state(state_object(self._snapshot))
            dead = []
            for conn in clients:
                try:
                    conn.sendall(data)
                except OSError:
                    dead.append(conn)
            self._state_sent += 1
            self._state_times.append(now)
            if dead:
                with self._clients_lock:
                    self._state_clients = [s for s in self._state_clients if s not in dead]
                for s in dead:
                    _close(s)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass


# -- the camera: a process of its own -------------------------------------------------------------------


class _CameraProcess:
    """The networked camera: a spawned process with its own rendering copy of the world, fed the physics world's
    poses at the camera's rate; it renders and publishes camera/calibration, color and depth on the bus."""

    def __init__(self, config: EmulatorConfig, first: dict) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_camera_main, args=(replace(config, faults=()), child), name="jaka-camera",
                                 daemon=True)
        self._proc.start()
        child.close()
        self.frames = self.skipped = 0
        self._busy = False
        self.error: str | None = None

    def offer(self, snapshot: dict) -> None:
        """Hand the camera the world as it is now, unless it is still busy with the last frame (then the frame is
        skipped and counted, as a camera drops frames)."""
        while self._conn.poll():
            try:
                kind, value = self._conn.recv()
            except (EOFError, OSError):
                self.error = "the camera process ended"
                return
            if kind == "done":
                self.frames, self._busy = value, False
            elif kind == "ready":
                self._busy = False
            elif kind == "error":
                self.error = value
        if self._busy or self.error is not None or not self._proc.is_alive():
            self.skipped += 1
            return
        try:
            self._conn.send(("frame", snapshot))
            self._busy = True
        except OSError:
            self.error = "the camera process ended"

    def reset(self, seed: int) -> None:
        """Lay the camera's copy of the world out from ``seed`` too (what the physics world's snapshots do not
        carry: the fixtures' places)."""
        try:
            self._conn.send(("reset", int(seed)))
        except OSError:
            self.error = "the camera process ended"

    def close(self) -> None:
        try:
            self._conn.send(("stop", None))
        except OSError:
            pass
        self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
        self._conn.close()


def _camera_main(config: EmulatorConfig, conn) -> None:
    """The camera process: build the rendering world, then for each snapshot pose it, render, publish."""
    from capture.bus import Bus
    from capture.cores.convert import calibration, color_image, depth_image
    from capture.perception.camera import DepthNoise, SapienCameraSource
    from twin.cell import Cell, ensure_vulkan_icd

    ensure_vulkan_icd()
    bus = None
    try:
        cell = Cell(config.cell_config(render=True))
        cell.reset(config.seed)
        source = SapienCameraSource(cell, noise=DepthNoise() if config.depth_noise else None, seed=config.seed + 7919)
        arts = {a.name: a for a in cell.scene.get_all_articulations()}
        import sapien

        bodies = {e.name: e for e in cell.scene.entities
                  if e.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent) is not None}
        bus = Bus(config.camera_bus, node="jaka-camera")
        pubs = {s: bus.publisher(s) for s in ("camera/calibration", "camera/color", "camera/depth")}
        cell.render()  # the first frame compiles the shaders (seconds): not on a frame's time
        conn.send(("ready", 0))
        frames = 0
        while True:
            kind, snap = conn.recv()
            if kind == "stop":
                break
            if kind == "reset":  # a new episode's world (the arm and the moving bodies come with each frame)
                cell.reset(int(snap))
                arts = {a.name: a for a in cell.scene.get_all_articulations()}
                bodies = {e.name: e for e in cell.scene.entities
                          if e.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent) is not None}
                continue
            for name, q in snap["arts"]:
                if name in arts:
                    arts[name].set_qpos(np.asarray(q, np.float32))
            for name, p, q in snap["bodies"]:
                if name in bodies:
                    bodies[name].set_pose(sapien.Pose(p, q))
            frame = source.read()
            # Stamped on the wall clock at the instant the world was as drawn, as a networked camera with
            # synchronised time (PTP, NTP) stamps its frames: a real cell's session clock is the wall clock.
            at = int(snap["wall_ns"])
            h, w = frame.depth.shape
            pubs["camera/calibration"].put(calibration(frame.intrinsics, w, h, 0.0, at))
            pubs["camera/color"].put(color_image(frame.color, 0.0, at))
            pubs["camera/depth"].put(depth_image(frame.depth, 0.0, at))
            frames += 1
            conn.send(("done", frames))
    except (EOFError, KeyboardInterrupt):
        pass
    except Exception as error:  # noqa: BLE001 - told to the emulator, which counts the frames as skipped
        try:
            conn.send(("error", f"{type(error).__name__}: {error}"))
        except OSError:
            pass
    finally:
        if bus is not None:
            bus.close()
        conn.close()
