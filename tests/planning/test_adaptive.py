import math

import numpy as np
import pytest

from planning.adaptive import CLOSING_HORIZON, DroHistory, Mode, drives_geometry, switch_distance
from twincell.errors import ConfigError
from twincell.spec import PlannerParams


def choose_mode(d_ro, d_t, mode="adaptive", **where) -> Mode:
    """The planner's choice (``planning.planner.AdaptivePlanner.mode``) for one cell."""
    return Mode.GEOMETRY if bool(drives_geometry(mode, d_ro, switch_distance(d_t, **where))) else Mode.RL


def test_switch_hands_over_to_rl_at_d_t():
    assert choose_mode(0.2901, 0.29) is Mode.GEOMETRY
    assert choose_mode(0.29, 0.29) is Mode.RL  # D_ro ≤ D_T: the policy acts
    assert choose_mode(0.05, 0.29) is Mode.RL
    assert choose_mode(math.inf, 0.29) is Mode.GEOMETRY  # no obstacle in the cell


def test_the_pure_and_geometry_modes_ignore_d_ro():
    assert choose_mode(0.01, 0.29, mode="geometry") is Mode.GEOMETRY
    assert choose_mode(5.0, 0.29, mode="pure") is Mode.RL
    np.testing.assert_array_equal(drives_geometry("geometry", np.array([0.0, 9.0]), 0.29), [True, True])


def test_switch_distance_must_be_positive():
    with pytest.raises(ConfigError, match="D_T"):
        PlannerParams(d_t=0.0)


def test_the_task_zone_keeps_the_straight_line_near_the_manipulation_until_its_floor():
    # Approaching (stage 1) 10 cm from the grasp, the plate 0.25 m away: inside D_T, outside D_F.
    assert choose_mode(0.25, 0.29, stage=1, d_gt=0.10, floor=0.18, task_zone=0.15) is Mode.GEOMETRY
    assert choose_mode(0.25, 0.29, stage=1, d_gt=0.10, floor=0.18, task_zone=0.0) is Mode.RL  # the paper's rule
    assert choose_mode(0.25, 0.29, stage=1, d_gt=0.20, floor=0.18, task_zone=0.15) is Mode.RL  # outside the zone
    assert choose_mode(0.18, 0.29, stage=1, d_gt=0.10, floor=0.18, task_zone=0.15) is Mode.RL  # at the floor: the policy
    # Executing (stage 3), the zone is about the goal: D_gp counts and D_gt does not.
    assert choose_mode(0.25, 0.29, stage=3, d_gt=0.0, d_gp=0.30, floor=0.18, task_zone=0.15) is Mode.RL
    assert choose_mode(0.25, 0.29, stage=3, d_gt=0.5, d_gp=0.05, floor=0.18, task_zone=0.15) is Mode.GEOMETRY


def test_the_switch_distance_broadcasts_over_cells_and_never_exceeds_d_t():
    d = switch_distance(0.29, np.array([1, 2, 3, 3]), np.array([0.1, 0.3, 0.1, 0.1]), np.array([0.3, 0.3, 0.3, 0.1]),
                        floor=0.18, task_zone=0.15)
    np.testing.assert_array_equal(d, [0.18, 0.29, 0.29, 0.18])
    assert switch_distance(0.12, 1, 0.05, floor=0.18, task_zone=0.15) == 0.12  # floor > D_T: D_T stays
    d = switch_distance(0.29, 1, np.array([0.1, 0.2]), floor=0.18, task_zone=0.15)
    np.testing.assert_array_equal(drives_geometry("adaptive", np.array([0.2, 0.2]), d), [True, False])


def test_a_negative_task_zone_or_a_zero_safety_distance_or_floor_is_refused():
    with pytest.raises(ConfigError, match="task_zone"):
        PlannerParams(task_zone=-0.1)
    with pytest.raises(ConfigError, match="D_F"):
        PlannerParams(d_f=0.0)
    with pytest.raises(ConfigError, match="zone-floor"):
        PlannerParams(zone_floor=0.0)


def test_an_obstacle_closing_in_widens_the_task_zone_switch_distance_up_to_d_t():
    zone = dict(stage=1, d_gt=0.05, floor=0.18, task_zone=0.15)
    assert switch_distance(0.29, closing=0.05, **zone) == pytest.approx(0.18 + 0.05 * CLOSING_HORIZON)
    assert switch_distance(0.29, closing=0.5, **zone) == 0.29  # never beyond D_T
    assert switch_distance(0.29, closing=-0.1, **zone) == 0.18  # a receding obstacle: D_F
    assert switch_distance(0.29, stage=1, d_gt=0.3, floor=0.18, task_zone=0.15, closing=0.0) == 0.29  # outside
    # A plate coming at 10 cm/s reaches the arm at the grasp 0.25 m away: the policy, not the straight line.
    assert choose_mode(0.25, 0.29, closing=0.10, **zone) is Mode.RL
    assert choose_mode(0.25, 0.29, closing=0.0, **zone) is Mode.GEOMETRY


def test_the_closing_speed_is_fitted_over_the_window_and_starts_at_zero():
    history = DroHistory(3)
    history.push(np.array([0.5, 0.5, np.inf]))
    np.testing.assert_array_equal(history.closing(), 0.0)  # a new episode holds its first D_ro
    for k in range(1, 7):
        history.push(np.array([0.5 - 0.005 * k, 0.5 + 0.005 * k, np.inf]))  # closing, receding, absent
    np.testing.assert_allclose(history.closing(), [0.10, 0.0, 0.0], atol=1e-12)
    history.push(np.array([9.0, 0.3, 9.0]), np.array([False, True, False]))  # only the rows stepped move
    assert history.values[0, -1] == pytest.approx(0.47) and history.values[1, -1] == 0.3
    history.reset(np.array([True, False, False]))  # a new episode in the first cell: its window refills
    history.push(0.2, np.array([True, False, False]))
    np.testing.assert_array_equal(history.values[0], 0.2)
    assert history.closing()[0] == 0.0 and history.values[1, -1] == 0.3


def test_the_default_zone_covers_the_cell_so_only_a_closing_obstacle_hands_over_far_from_the_target():
    """The default planner asks the policy far from the grasp too only when the plate closes in: the zone is wider
    than the cell's workspace box corner to corner, so no TCP-target distance reaches its edge."""
    from planning.control import WORKSPACE_HIGH, WORKSPACE_LOW

    p = PlannerParams()
    widest = float(np.linalg.norm(WORKSPACE_HIGH - WORKSPACE_LOW))
    assert p.task_zone > widest
    far = dict(stage=1, d_gt=widest, floor=p.zone_floor, task_zone=p.task_zone)
    assert choose_mode(0.25, p.d_t, closing=0.0, **far) is Mode.GEOMETRY  # passing by at 25 cm: the straight line
    assert choose_mode(0.25, p.d_t, closing=0.2, **far) is Mode.RL  # closing at 20 cm/s: the policy
    assert choose_mode(p.zone_floor - 0.01, p.d_t, closing=0.0, **far) is Mode.RL  # within the floor: the policy
    assert choose_mode(0.25, p.d_t, closing=0.0, **{**far, "task_zone": 0.0}) is Mode.RL  # the paper's rule


def test_the_zone_floor_is_d_f_where_the_policy_may_only_rise():
    """Below RL_FLOOR the policy may only lift the gripper, so it is handed the arm at D_F, not the lower floor."""
    from planning.adaptive import zone_floor_at
    from planning.control import RL_FLOOR

    assert zone_floor_at(RL_FLOOR + 0.05, 0.15, 0.18) == 0.15
    assert zone_floor_at(RL_FLOOR - 0.01, 0.15, 0.18) == 0.18
    assert zone_floor_at(RL_FLOOR - 0.01, 0.20, 0.18) == 0.20  # a floor above D_F stays
    np.testing.assert_array_equal(zone_floor_at(np.array([0.05, 0.30]), 0.15, 0.18), [0.18, 0.15])
    p = PlannerParams()
    low = dict(stage=3, d_gt=0.0, d_gp=0.05, task_zone=p.task_zone)
    d_ro = (p.zone_floor + p.d_f) / 2  # between the two floors, the plate not closing in
    assert choose_mode(d_ro, p.d_t, floor=zone_floor_at(0.30, p.zone_floor, p.d_f), **low) is Mode.GEOMETRY
    assert choose_mode(d_ro, p.d_t, floor=zone_floor_at(0.05, p.zone_floor, p.d_f), **low) is Mode.RL
