"""The planner's joint speed cap for a JAKA arm: off by default (the twin's rated speeds, byte for byte), and with
``PLANNER_JOINT_SPEED_CAP`` every scripted target passes the driver's own segment check, however the commands are
timed against the driver's cubic."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from capture.robots.jaka.driver import PLANNER_JOINT_SPEED_CAP, SERVO_SPEED_LIMIT, DriverConfig, Segment, segment_violation
from planning import kinematics, zu3
from planning.control import MAX_JOINT_STEP, JointMotion, max_joint_step
from twincell.errors import ConfigError
from twincell.spec import PlannerParams
from twincell.verbs.options import add_planner_options, planner_params


def test_no_cap_is_the_rated_speeds_themselves():
    assert max_joint_step(0.0) is MAX_JOINT_STEP
    assert JointMotion().max_step is MAX_JOINT_STEP
    np.testing.assert_allclose(max_joint_step(1.0), np.minimum(zu3.VELOCITY, 1.0) / zu3.CONTROL_HZ)


def test_the_jaka_cap_is_six_tenths_of_the_servo_limit():
    assert PLANNER_JOINT_SPEED_CAP == pytest.approx(0.6 * 3.14)
    assert PLANNER_JOINT_SPEED_CAP * 5 / 3 <= SERVO_SPEED_LIMIT.min() + 1e-12


def test_a_capped_motion_limits_each_step_from_the_last_command_too():
    q0 = zu3.HOME_Q.copy()
    motion = JointMotion(speed_cap=1.0)
    step = 1.0 / zu3.CONTROL_HZ
    q1 = motion.command(kinematics.tcp_pose(q0 + np.array([0.3, 0, 0, 0, 0, 0])), q0, tcp_z=0.3)
    assert abs(q1[0] - q0[0]) <= step + 1e-12
    # The arm lags (its measured joints are still at q0) and the goal reverses: the step is kept from q1.
    q2 = motion.command(kinematics.tcp_pose(q0 - np.array([0.3, 0, 0, 0, 0, 0])), q0 + np.array([0.02, 0, 0, 0, 0, 0]),
                        tcp_z=0.3)
    assert np.all(np.abs(q2 - q1) <= step + 1e-12)


def test_a_capped_step_keeps_the_tcp_on_its_line_where_a_clip_per_joint_bends_it():
    """A fast descent onto a part (3.7 cm in one step, as D_S asks) under the JAKA cap: the capped command's TCP
    stays within a millimetre of the line to the goal; clipping each joint on its own leaves it centimetres off."""
    from planning.control import limit_joint_step
    from planning.kinematics import ik_tcp_nearest
    from planning.transforms import down_pose

    q0 = ik_tcp_nearest(down_pose(np.array([0.43, 0.04, 0.10])), zu3.HOME_Q).q
    start = kinematics.tcp_pose(q0)[:3, 3]
    goal = down_pose(start + np.array([0.0, 0.0, -0.037]))
    q_goal = ik_tcp_nearest(goal, q0).q
    cap = max_joint_step(PLANNER_JOINT_SPEED_CAP)
    assert np.any(np.abs(q_goal - q0) > cap)  # the cap binds

    def off_line(q):
        p = kinematics.tcp_pose(q)[:3, 3] - start
        axis = (goal[:3, 3] - start) / np.linalg.norm(goal[:3, 3] - start)
        return float(np.linalg.norm(p - axis * (p @ axis)))

    capped = JointMotion(speed_cap=PLANNER_JOINT_SPEED_CAP).command(goal, q0, tcp_z=0.05)
    assert np.all(np.abs(capped - q0) <= cap + 1e-12) and off_line(capped) < 0.001
    assert off_line(limit_joint_step(q_goal, q0, cap)) > 3 * off_line(capped)


def test_the_cap_is_checked_and_generated_as_a_cli_option():
    with pytest.raises(ConfigError, match="joint_speed_cap"):
        PlannerParams(joint_speed_cap=-1.0)
    p = argparse.ArgumentParser()
    add_planner_options(p)
    assert planner_params(p.parse_args([])) == PlannerParams()
    assert planner_params(p.parse_args(["--joint-speed-cap", "1.5"])).joint_speed_cap == 1.5


@pytest.mark.parametrize("period", [0.045, 0.05, 0.052])
def test_every_scripted_pick_place_target_passes_the_driver_check_under_the_cap(period):
    """Commands ``period`` apart: before the last segment ended (the cubic starts moving), or after (from rest)."""
    from planning.planner import AdaptivePlanner
    from twin.cell import Cell, CellConfig

    config = DriverConfig()
    cell = Cell(CellConfig(task="pick_place", obstacle=None))
    state = cell.reset(1)
    planner = AdaptivePlanner("pick_place", PlannerParams(mode="geometry", joint_speed_cap=PLANNER_JOINT_SPEED_CAP))
    planner.observe(state)
    segment, last = Segment.hold(state.qpos.copy(), 0.0), state.qpos.copy()
    refused = []
    for k in range(400):
        goal, gripper_open, _ = planner.geometry_goal(state)
        q = planner.joint_targets(goal, state.qpos, float(state.tcp_pose[2, 3]))
        q = last if q is None else np.asarray(q, float)
        q0, v0 = segment.at(k * period)
        v1 = (q - last) / config.control_period  # the driver's "twin" end velocity
        reason = segment_violation(q0, v0, q, v1, config, f"step {k}")
        if reason:
            refused.append(reason)
        segment, last = Segment(k * period, config.control_period, q0, v0, q, v1), q
        state = cell.step(q, gripper_open)
        planner.observe(state)
        if state.success:
            break
    assert state.success, "the capped geometry planner should still finish the pick"
    assert refused == []
