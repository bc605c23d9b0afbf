"""The JAKA driver against the emulated controller on loopback: the startup sequence, servoing to a target in the
emulator's physics, refusals before the wire, and each fault ending in its named outcome with the arm held."""

from __future__ import annotations

import math
import re
import threading
import time

import numpy as np
import pytest

from capture.bus import free_port
from capture.robots.jaka import protocol as P
from capture.robots.jaka.driver import (OUTCOMES, CommandRefused, DriverConfig, DriverHalted, JakaConnectionError,
                                        JakaDriver, JakaStartupError)
from capture.robots.jaka.emulator import EmulatorConfig, JakaEmulator
from planning import zu3
from twincell.errors import ConfigError

pytestmark = pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")


@pytest.fixture
def cell():
    """An emulator factory and a driver factory; everything is stopped and checked for leftovers at the end."""
    made: list = []

    def emulator(**kw) -> JakaEmulator:
        base = dict(command_port=free_port(), state_port=free_port(), camera=False, state_period=0.008)
        base.update(kw)
        e = JakaEmulator(EmulatorConfig(**base)).start()
        made.append(e)
        return e

    def driver(e: JakaEmulator, **kw) -> tuple[JakaDriver, list]:
        kw.setdefault("state_timeout", 0.5)  # margin for a stalled shared machine; late-state stalls 1 s
        events: list = []
        d = JakaDriver(DriverConfig(command_port=e.command_port, state_port=e.state_port, **kw), on_safety=events.append)
        made.append(d)
        return d.start(), events

    yield emulator, driver
    for thing in reversed(made):
        if isinstance(thing, JakaDriver):
            thing.close()
            assert not any(t.is_alive() for t in thing._threads), "a driver thread outlived close()"
            assert not [e for e in thing.extra_events if "driver thread" in e.reason]
        else:
            thing.stop()
            assert thing.error is None
            assert not any(t.is_alive() for t in thing._threads)


def _move(d: JakaDriver, q0: np.ndarray, delta: np.ndarray, steps: int, stop: threading.Event | None = None,
          gripper_open: bool = True) -> int:
    """Command q0 -> q0 + delta in ``steps`` 20 Hz steps; returns how many went out before the run ended."""
    for i in range(1, steps + 1):
        if stop is not None and stop.is_set() or d.halted:
            return i - 1
        try:
            d.command(q0 + delta * i / steps, gripper_open, for_step=i)
        except DriverHalted:
            return i - 1
        time.sleep(0.05)
    return steps


def _held(e: JakaEmulator, settle: float = 0.1, window: float = 0.3) -> float:
    """How far the emulator's arm moved over ``window`` s, after ``settle`` s."""
    time.sleep(settle)
    a = e.joints()
    time.sleep(window)
    return float(np.abs(e.joints() - a).max())


def test_startup_powers_enables_and_enters_servo_mode(cell):
    emulator, driver = cell
    e = emulator()
    d, events = driver(e)
    names = [c["cmdName"] for _, _, c in e.received]
    assert names[:3] == ["power_on", "enable_robot", "servo_move"] and e.received[2][2]["relFlag"] == 1
    time.sleep(0.02)  # the snapshot is the controller after its last servo cycle
    snap = e.snapshot()
    assert snap.powered_on and snap.enabled and snap.servo_mode
    state = d.latest_state()
    assert state.age < 0.1 and np.allclose(state.state.joints_rad, zu3.HOME_Q, atol=1e-5)
    time.sleep(0.1)
    holding = np.array(e.servo_targets())
    assert len(holding) >= 8 and np.abs(holding - zu3.HOME_Q).max() < 1e-5  # a holding servo_j every cycle
    assert events == [] and d.safety_events() == []
    d.close()
    assert not e.snapshot().servo_mode and e.received[-1][2] == {"cmdName": "servo_move", "relFlag": 0}


def test_the_driver_servos_the_emulated_arm_to_a_target(cell):
    emulator, driver = cell
    e = emulator()
    d, events = driver(e)
    q0 = np.asarray(d.latest_state().state.joints_rad)
    delta = np.array([0.3, -0.2, 0.25, 0.15, -0.2, 0.3])
    assert _move(d, q0, delta, 20) == 20  # 1 s, at most 0.3 rad/s per joint
    time.sleep(0.12)
    assert np.abs(e.joints() - (q0 + delta)).max() < 2e-3
    assert np.abs(np.asarray(d.latest_state().state.joints_rad) - (q0 + delta)).max() < 2e-3
    assert events == []
    sent = np.array(e.servo_targets())
    steps = np.abs(np.diff(sent, axis=0)).max(axis=0) / P.SERVO_CYCLE_S
    assert np.all(steps <= np.minimum(zu3.VELOCITY, math.pi) + 1e-6)


def test_the_gripper_follows_the_command_through_the_tool_output(cell):
    emulator, driver = cell
    e = emulator()
    d, _ = driver(e)
    q0 = np.asarray(d.latest_state().state.joints_rad)
    _move(d, q0, np.zeros(6), 6, gripper_open=False)
    assert e.snapshot().tio_dout[0] == 1 and e.snapshot().gripper_width < 0.005
    assert d.latest_state().state.tio_dout[0] == 1 and d.latest_state().gripper_open is False
    _move(d, q0, np.zeros(6), 6, gripper_open=True)
    assert e.snapshot().tio_dout[0] == 0 and e.snapshot().gripper_width > zu3.GRIPPER_STROKE - 0.002
    dos = [c for _, _, c in e.received if c["cmdName"] == "set_digital_output"]
    assert [c["value"] for c in dos] == [1, 0]  # sent on change only


def test_a_target_past_a_joint_limit_is_refused_before_the_wire(cell):
    emulator, driver = cell
    e = emulator()
    d, events = driver(e)
    time.sleep(0.05)
    q = np.asarray(d.latest_state().state.joints_rad).copy()
    q[1] = zu3.UPPER[1] + 0.05
    with pytest.raises(CommandRefused, match="joint 2"):
        d.command(q, True, for_step=1)
    assert [ev.outcome for ev in events] == ["limit"]
    time.sleep(0.05)
    targets = np.array(e.servo_targets())
    assert np.all(targets <= zu3.UPPER) and np.all(targets >= zu3.LOWER)
    assert not e.snapshot().servo_mode and not e.snapshot().protective_stop  # held by the driver, not stopped
    assert _held(e) < 1e-4
    with pytest.raises(DriverHalted, match="limit"):
        d.command(q, True, for_step=2)


def test_a_step_over_the_speed_limit_is_refused_before_the_wire(cell):
    emulator, driver = cell
    e = emulator()
    d, events = driver(e)
    time.sleep(0.05)
    q = np.asarray(d.latest_state().state.joints_rad).copy()
    q[3] += 0.2  # 0.2 rad in 50 ms: 4 rad/s on average, over 180 deg/s
    with pytest.raises(CommandRefused, match="joint 4"):
        d.command(q, True, for_step=1)
    assert [ev.outcome for ev in events] == ["limit"]
    time.sleep(0.05)
    assert np.abs(np.array(e.servo_targets()) - zu3.HOME_Q).max() < 1e-5  # only holding targets reached the wire


@pytest.mark.parametrize("fault, outcome", [
    ("drop-connection@0.3", "connection_lost"),
    ("protective-stop@0.3", "protective_stop"),
    ("estop@0.3", "emergency_stop"),
    ("late-state@0.3:1.0", "state_stale"),
    ("error-reply@0.3", "controller_error"),
])
def test_each_fault_ends_the_run_with_its_outcome_and_the_arm_held(cell, fault, outcome):
    emulator, driver = cell
    e = emulator(faults=(fault,))
    d, events = driver(e)
    q0 = np.asarray(d.latest_state().state.joints_rad)
    sent = _move(d, q0, np.array([0.4, 0, 0, 0, 0.4, 0]), 30)  # would take 1.5 s; the fault comes at 0.3 s
    assert sent < 30
    assert [ev.outcome for ev in events] == [outcome], [(ev.outcome, ev.reason) for ev in events]
    assert d.safety_events()[0].outcome == outcome and d.halted
    assert outcome in OUTCOMES and events[0].reason
    assert _held(e) < 2e-4, "the emulated arm kept moving after the fault"
    assert not e.snapshot().servo_mode
    n = len(e.servo_targets())
    time.sleep(0.1)
    assert len(e.servo_targets()) == n  # the driver never retried


def test_a_stalled_command_source_trips_the_watchdog(cell):
    emulator, driver = cell
    e = emulator()
    d, events = driver(e, watchdog=0.25)
    q0 = np.asarray(d.latest_state().state.joints_rad)
    d.command(q0 + [0.02, 0, 0, 0, 0, 0], True, for_step=1)
    stalled = time.monotonic()
    deadline = stalled + 2.0
    while not events and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [ev.outcome for ev in events] == ["watchdog"]
    assert 0.25 <= events[0].time - stalled < 0.6
    # the hold (servo_move 0) is sent before the event but without waiting for the reply: the emulator takes it
    # on its own thread, so on a loaded machine it may still be in servo mode the instant the event arrives
    left = time.monotonic() + 0.5
    while e.snapshot().servo_mode and time.monotonic() < left:
        time.sleep(0.005)
    assert not e.snapshot().servo_mode, "the controller was still in servo mode 0.5 s after the watchdog"
    assert _held(e, settle=0.0) < 1e-4


def test_a_refused_connection_names_the_address_and_what_to_check():
    port = free_port()
    with pytest.raises(JakaConnectionError, match=f"127.0.0.1:{port}.*check"):
        JakaDriver(DriverConfig(command_port=free_port(), state_port=port, connect_timeout=0.5)).start()


@pytest.mark.parametrize("field, unit", [("watchdog", "(s)"), ("home_speed", "(rad/s)"), ("home_accel", "(rad/s^2)"),
                                         ("home_tolerance", "(rad)")])
def test_a_bad_driver_setting_is_refused_in_its_own_unit(field, unit):
    with pytest.raises(ConfigError, match=re.escape(f"DriverConfig.{field} must be a positive number {unit}, got -1")):
        DriverConfig(**{field: -1})


def test_startup_refuses_a_controller_in_emergency_stop(cell):
    emulator, driver = cell
    e = emulator()
    e.press_estop()
    time.sleep(0.05)
    with pytest.raises(JakaStartupError, match="emergency stop"):
        driver(e)
    assert not [c for _, _, c in e.received if c["cmdName"] in ("power_on", "servo_move")]


def test_startup_moves_the_arm_home_with_a_joint_move_before_servo_mode(cell):
    emulator, driver = cell
    e = emulator()
    d, _ = driver(e)
    q0 = np.asarray(d.latest_state().state.joints_rad)
    away = np.array([0.3, -0.2, 0.25, 0.15, -0.2, 0.3])
    assert _move(d, q0, away, 20) == 20
    d.close()
    time.sleep(0.1)
    assert np.abs(e.joints() - zu3.HOME_Q).max() > 0.2
    before = len(e.received)
    d, events = driver(e, home=tuple(zu3.HOME_Q))
    names = [c["cmdName"] for _, _, c in list(e.received)[before:]]
    assert names[:4] == ["power_on", "enable_robot", "joint_move", "servo_move"]
    assert np.abs(np.asarray(d.latest_state().state.joints_rad) - zu3.HOME_Q).max() <= 0.002
    assert np.abs(e.joints() - zu3.HOME_Q).max() <= 0.002 and events == []
    d.close()
    before = len(e.received)
    d, _ = driver(e, home=tuple(zu3.HOME_Q))  # already home: no move
    assert "joint_move" not in [c["cmdName"] for _, _, c in list(e.received)[before:]]
    with pytest.raises(Exception, match="outside the joint limits"):
        DriverConfig(home=tuple(zu3.UPPER + 0.1))
