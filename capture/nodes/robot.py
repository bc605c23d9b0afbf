"""The robot node: a real cell's robot in place of the plant. Each episode it starts a JAKA driver (servo mode:
the controller holds the arm), then every 50 ms of wall clock publishes the robot state and tf the driver's
latest state gives (``capture.cores.robot``), and hands the driver the command that answers that state when it
comes in time. The twin's state says when the task is done; the driver says when a safety fault ended the run
(then ``robot/safety`` and the episode's end say which, the arm is held, and the session ends: a stop is
never cleared by software). Realtime only: the robot does not wait for the planner.

The newest camera frame since the last state is named in each state (``camera_sequence``), from the camera's
``camera/calibration`` sequence numbers, which ``camera/color`` and ``camera/depth`` share (a camera publishes
the three together, calibration first); perception pairs each named frame with the state's tf.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import replace

from capture.cores.robot import Reading, RobotCore, joints_at
from capture.messages import CameraCalibration, RobotCommand, TwinState
from capture.nodes.base import NodeContext, log
from capture.nodes.configs import driver_config, robot_config
from capture.robots.jaka.driver import CommandRefused, DriverHalted, JakaConnectionError, JakaDriver, JakaDriverError
from capture.robots.jaka.gripper import held_width

EXPECTED = {"recorder", "perception", "twin", "planner"}
PERIOD = 0.05


def main(ctx: NodeContext) -> None:
    from twin.cell import camera_pose

    s = ctx.settings
    core = RobotCore(robot_config(s), camera_pose())
    sub = ctx.bus.subscribe("robot/command", "twin/state", "camera/calibration")
    ctx.bus.announce()
    missing = ctx.bus.wait_for_nodes(EXPECTED, timeout=60.0, stop=ctx.stop)
    if ctx.stop.is_set():
        return
    if missing:
        raise RuntimeError(f"nodes {sorted(missing)} did not come up within 60 s")
    time.sleep(0.3)  # their subscriptions reach this session's routing tables
    camera = _Frames()
    for episode in range(s.episodes):
        if ctx.stop.is_set():
            break
        if not _episode(ctx, core, sub, camera, episode, last=episode == s.episodes - 1):
            break  # a safety outcome ends the session


class _Frames:
    """The newest camera frame seen (its sequence and wall-clock stamp) and the newest one a state has named."""

    def __init__(self) -> None:
        self.newest = self.named = 0
        self.stamp_ns = 0

    def see(self, sequence: int, calib: CameraCalibration | None) -> None:
        if sequence > self.newest and calib is not None:
            self.newest = sequence
            self.stamp_ns = calib.timestamp.seconds * 1_000_000_000 + calib.timestamp.nanos

    def take(self, since_ns: int) -> tuple[int, int]:
        """The frame for the next state and its stamp: the newest, if no state has named it yet and it was taken
        after ``since_ns`` (the episode's start: a frame from before shows the last episode's world); (0, 0)
        otherwise."""
        if self.newest > self.named and self.stamp_ns >= since_ns:
            self.named = self.newest
            return self.newest, self.stamp_ns
        return 0, 0


def _episode(ctx: NodeContext, core: RobotCore, sub, camera: _Frames, episode: int, last: bool) -> bool:
    """Run one episode; False when it ended on a safety outcome (or the robot could not start)."""
    history: deque = deque(maxlen=64)  # (wall ns, joints) of the latest state objects, for the frames' instants

    def on_state(state, _received: float) -> None:
        history.append((time.time_ns(), state.joints_rad))

    driver = JakaDriver(driver_config(ctx.settings), on_state=on_state)  # its outcome is read at each step
    try:
        driver.start()
    except JakaDriverError as error:
        outcome = "connection_lost" if isinstance(error, JakaConnectionError) else getattr(error, "outcome",
                                                                                           "controller_error")
        log(ctx.name, f"episode {episode}: the robot did not start ({error}); the session ends")
        ctx.publish(core.start_episode(episode, time.time_ns(), last))
        ctx.publish([core.safety_event(outcome, str(error)), core.end_event(core.judge(outcome, False))])
        driver.close()
        return False
    try:
        began = time.time_ns()  # after servo_move 1: the emulator's world is the new episode's from here
        ctx.publish(core.start_episode(episode, began, last))
        executed: int | None = None
        tick = time.monotonic()
        ready_at = tick  # when the next command may go to the driver
        late = 0
        while True:
            safety = driver.outcome.outcome if driver.outcome is not None else None
            outcome = core.judge(safety, ctx.stop.is_set())
            reading = _reading(driver)
            frame, frame_ns = camera.take(began)
            at_frame = None
            if frame:
                q = joints_at(list(history), frame_ns)
                at_frame = replace(reading, joints=q, at_ns=frame_ns) if q is not None else None
            ctx.publish(core.step(reading, executed, frame, final=outcome is not None, frame=at_frame))
            if outcome is not None:
                if safety is not None:
                    log(ctx.name, f"episode {episode}: {safety}: {driver.outcome.reason}")
                    ctx.publish([core.safety_event(safety, driver.outcome.reason)])
                ctx.publish([core.end_event(outcome)])
                return safety is None
            step, executed = core.step_index - 1, None
            tick += PERIOD
            if time.monotonic() - tick > PERIOD:  # fell a period behind (a stalled machine): do not sprint
                late += 1
                if late == 1 or late % 100 == 0:
                    log(ctx.name, f"{late} control period(s) started late")
                tick = time.monotonic()
            waiting = None  # the command of this step, until a period after the last one went to the driver
            while (left := tick - time.monotonic()) > 0:
                if waiting is not None and time.monotonic() >= ready_at:
                    sent = _send(driver, waiting[0], step, ctx.settings)
                    if sent is not None:
                        executed, ready_at = waiting[1], sent.t0 + PERIOD
                    waiting = None
                    continue
                wake = min(left, ready_at - time.monotonic()) if waiting is not None else left
                sample = sub.get(timeout=max(wake, 0.0))
                if sample is None:
                    continue
                suffix = ctx.suffix(sample)
                if suffix == "camera/calibration":
                    camera.see(sample.sequence, ctx.decode(sample, CameraCalibration))
                elif suffix == "twin/state":
                    twin = ctx.decode(sample, TwinState)
                    if twin is not None:
                        core.see_twin(twin)
                elif suffix == "robot/command" and executed is None and waiting is None:
                    command = ctx.decode(sample, RobotCommand)
                    if command is not None and command.header.episode == episode and command.for_step == step:
                        waiting = (command, sample.sequence)
    finally:
        driver.close()


def _injected(settings, step: int, targets: list[float]) -> list[float]:
    """A fault test's hook (``SessionSettings.inject``, "limit@STEP"): that step's targets with joint 2 past its
    upper limit, which the driver must refuse before the wire. Every other step's, unchanged."""
    if settings.inject is not None and settings.inject == f"limit@{step}":
        from planning import zu3

        targets = list(targets)
        targets[1] = float(zu3.UPPER[1]) + 0.05
    return targets


def _send(driver: JakaDriver, command: RobotCommand, step: int, settings=None):
    """Hand one command to the driver; its segment, or None when the driver refused it or has halted (its
    outcome says why, at the next step). Commands go at least a control period apart, so that each cubic starts
    from rest at the last target: its peak is then at most 4/3 of the step's speed, inside the servo limit under
    the planner's cap (``capture.robots.jaka.driver.PLANNER_JOINT_SPEED_CAP``)."""
    try:
        targets = list(command.joint_targets)
        if settings is not None:
            targets = _injected(settings, step, targets)
        return driver.command(targets, bool(command.gripper_open), step)
    except (CommandRefused, DriverHalted):
        return None


def _reading(driver: JakaDriver) -> Reading:
    """The driver's latest state as the core's reading, its instant on the wall clock."""
    s = driver.latest_state()
    now_ns, now = time.time_ns(), time.monotonic()
    gripper = driver.config.gripper
    return Reading(joints=tuple(s.state.joints_rad), gripper_open=s.gripper_open is not False,
                   gripper_width=held_width(gripper, s.gripper_open, s.state.tio_din),
                   at_ns=now_ns - int((now - s.received) * 1e9))
