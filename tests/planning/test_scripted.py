"""The scripted stage machine: the push that slows down before its end, and a lost push approached afresh."""

import numpy as np
from pytest import approx

from planning.scripted import (EXECUTE_PHASE, SCRIPTS, SLOW_MIN_STEP, PlannerObservation, ScriptState, push_lost,
                               resync, scripted_step)

D_S = 0.037


def _push_step(distance: float) -> float:
    """How far the cube_push script moves the TCP in one step of its push, ``distance`` from the push's end."""
    push = next(i for i, p in enumerate(SCRIPTS["cube_push"]) if p.name == "push")
    goal = np.array([0.30, 0.0, 0.018])
    tcp = np.eye(4)
    tcp[:3, 3] = goal + [distance, 0.0, 0.0]
    state = ScriptState(phase=push, anchor=tcp.copy())
    _, nxt, _, phase = scripted_step("cube_push", state, PlannerObservation(tcp, tcp, goal), D_S)
    assert phase == "push"
    return float(np.linalg.norm(nxt[:3, 3] - tcp[:3, 3]))


def test_the_push_slows_down_before_its_end_so_the_cube_stops_with_the_fingers():
    slow = next(p for p in SCRIPTS["cube_push"] if p.name == "push").slow_within
    assert slow > D_S
    assert _push_step(0.11) == approx(D_S)                # full steps far from the end
    assert _push_step(slow / 2) == approx(D_S / 2)           # shrinking with what is left
    assert _push_step(0.004) == approx(0.004)                # the last step lands on it
    assert _push_step(0.008) == approx(SLOW_MIN_STEP)        # never slower than this
    # no other phase of any task slows down
    assert [p.name for s in SCRIPTS.values() for p in s if p.slow_within] == ["push"]


def _pose(x: float, y: float, z: float) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = [x, y, z]
    return out


# The cube's push point at x = 0.40, its goal 12 cm nearer the robot (-x).
PUSH_POINT, GOAL = _pose(0.40, 0.0, 0.018), np.array([0.28, 0.0, 0.018])


def _seen_from(x: float, y: float, z: float) -> PlannerObservation:
    return PlannerObservation(_pose(x, y, z), PUSH_POINT, GOAL)


def test_fingers_off_the_push_line_have_lost_the_cube():
    assert not push_lost(_seen_from(0.40, 0.0, 0.018))     # at the push point
    assert not push_lost(_seen_from(0.46, 0.005, 0.02))    # trailing on the line: the push catches up
    assert not push_lost(_seen_from(0.34, 0.0, 0.018))     # ahead of a sighting a frame old: still pushing
    assert push_lost(_seen_from(0.40, 0.03, 0.018))        # beside it
    assert push_lost(_seen_from(0.40, 0.0, 0.30))          # lifted away by the policy
    at_goal = PlannerObservation(_pose(0.28, 0.0, 0.018), _pose(0.28, 0.0, 0.018), GOAL)
    assert not push_lost(at_goal)                          # no line left: only the distance counts


def test_a_lost_push_starts_again_from_above_the_cube_where_it_is_now():
    push = EXECUTE_PHASE["cube_push"]
    state = ScriptState(phase=push, anchor=_pose(0.45, 0.1, 0.018), goal=GOAL)
    lifted = _seen_from(0.40, 0.0, 0.30)
    again = resync("cube_push", state, 3, lifted)
    assert again.phase == 0 and np.array_equal(again.anchor, PUSH_POINT) and np.array_equal(again.goal, GOAL)
    # while it approaches, the touched stage does not skip it ahead to the push...
    assert resync("cube_push", again, 3, lifted) is again
    # ...until the fingers are back at the push point
    assert resync("cube_push", again, 3, _seen_from(0.405, 0.0, 0.018)).phase == push
    # a push on its line goes on
    assert resync("cube_push", state, 3, _seen_from(0.42, 0.0, 0.018)) is state
    # and a grab task keeps its own rule: grabbed is grabbed, wherever the TCP is seen
    grab = ScriptState(phase=0, anchor=PUSH_POINT)
    assert resync("pick_place", grab, 3, lifted).phase == EXECUTE_PHASE["pick_place"]


def test_an_approach_aimed_where_the_cube_no_longer_is_starts_again():
    # approaching a push point the policy has since knocked the cube 3 cm away from
    stale = ScriptState(phase=1, anchor=_pose(0.43, 0.0, 0.018), goal=GOAL)
    again = resync("cube_push", stale, 3, _seen_from(0.43, 0.0, 0.10))
    assert again.phase == 0 and np.array_equal(again.anchor, PUSH_POINT)
    # an approach to where the cube is goes on
    fresh = ScriptState(phase=1, anchor=PUSH_POINT, goal=GOAL)
    assert resync("cube_push", fresh, 3, _seen_from(0.40, 0.0, 0.10)) is fresh


def test_a_cube_gone_past_its_goal_is_pushed_back_from_its_other_face():
    """The twin's task turns the push point and the goal point to the cube's near face once it is more
    than PAST beyond the goal; a push under way then starts again from above, aimed at that face."""
    from twin.tasks import CubePush

    cube = object.__new__(CubePush)  # the geometry only: no scene
    cube.goal = np.array([0.28, 0.0, CubePush.HALF])
    pose = np.eye(4)
    cube.target_pose = lambda: pose
    pose[:3, 3] = [0.40, 0.0, CubePush.HALF]
    far_push, far_goal = cube.grasp_pose(), cube.goal_position()
    assert cube.side() == 1.0 and far_push[0, 3] > 0.40 and far_goal[0] > 0.28
    pose[:3, 3] = [0.28 - CubePush.PAST - 0.005, 0.0, CubePush.HALF]
    near_push, near_goal = cube.grasp_pose(), cube.goal_position()
    assert cube.side() == -1.0 and near_push[0, 3] < pose[0, 3] and near_goal[0] < 0.28
    assert near_goal[0] == approx(0.28 - (far_goal[0] - 0.28))  # the same offset, on the other side
    pushing = ScriptState(phase=EXECUTE_PHASE["cube_push"], anchor=far_push, goal=far_goal)
    tcp = _pose(pose[0, 3] + 0.032, 0.0, 0.018)  # the fingers at the far face, as the cube slid on
    again = resync("cube_push", pushing, 3, PlannerObservation(tcp, near_push, near_goal))
    assert again.phase == 0 and np.array_equal(again.anchor, near_push)


def test_a_cube_knocked_off_its_line_or_turned_is_pushed_from_behind_toward_the_goal():
    """Off the goal's line by more than ASIDE, the push point stands behind the cube on the line from it to the
    goal, and the goal point ends that line; a turned cube's push point clears its corner; within the dead
    bands the push point is the x-axis one, to the bit (an undisturbed push, and the golden logs, as before)."""
    from twin.tasks import CubePush

    cube = object.__new__(CubePush)  # the geometry only: no scene
    cube.goal = np.array([0.28, 0.0, CubePush.HALF])
    pose = np.eye(4)
    cube.target_pose = lambda: pose
    pose[:3, 3] = [0.40, 0.003, CubePush.HALF]  # within ASIDE, unturned: along x
    straight = cube.grasp_pose()[:3, 3]
    assert np.array_equal(straight, CubePush.push_point(pose[:3, 3]))
    pose[:3, 3] = [0.40, -0.04, CubePush.HALF]  # 4 cm off the line
    push, goal = cube.grasp_pose()[:3, 3], cube.goal_position()
    heading = (cube.goal[:2] - pose[:2, 3]) / np.linalg.norm(cube.goal[:2] - pose[:2, 3])
    ahead = pose[:2, 3] - push[:2]  # from the push point to the cube: along the heading, the stand-off long
    assert ahead[0] * heading[1] - ahead[1] * heading[0] == approx(0.0, abs=1e-12) and ahead @ heading > 0
    # an unturned cube pushed at an angle reaches HALF·(|cos| + |sin|) of it along the push
    stand_off = CubePush.HALF * (abs(heading[0]) + abs(heading[1])) + CubePush.YAW_MARGIN + 0.012
    assert np.linalg.norm(ahead) == approx(stand_off)
    assert goal[:2] == approx(cube.goal[:2] - heading * stand_off)  # the push ends with the cube at the goal
    yaw = np.radians(45.0)  # on the line, turned by 45°: its corner reaches HALF·√2 along x
    pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    pose[:3, 3] = [0.40, 0.0, CubePush.HALF]
    corner = pose[0, 3] + CubePush.HALF * np.sqrt(2.0)
    clearance = cube.grasp_pose()[0, 3] - 0.01 - corner  # the closed fingers are 2 cm thick along x
    assert clearance == approx(0.002 + CubePush.YAW_MARGIN)
