"""The SAPIEN cell: kinematics agree with the simulator, collisions and D_ro behave, episodes are determined by the seed."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import sapien

from planning import kinematics, zu3
from planning.transforms import rotvec_to_matrix
from planning.stages import Stage
from twin.cell import Cell, CellConfig
from twin.distance import box_box_distance
from twin.obstacle import OBSTACLE_SHAPES, sample_motion
from twin.tasks import TASKS
from twincell.errors import ConfigError, UnknownNameError

ARM = ("link_1", "link_2", "link_3", "link_4", "link_5", "link_6")


def test_fk_matches_sapien_link_poses_over_1000_configurations():
    cell = Cell(CellConfig(obstacle=None))
    cell.reset(0)
    rng = np.random.default_rng(7)
    q = rng.uniform(np.maximum(zu3.LOWER, -np.pi), np.minimum(zu3.UPPER, np.pi), size=(1000, 6))
    frames = kinematics.fk_frames(q)
    worst_pos = worst_rot = 0.0
    for i in range(len(q)):
        cell.robot.set_qpos(np.concatenate([q[i], [0.0, 0.0]]))
        poses = cell.link_poses()
        for j, name in enumerate(ARM):
            worst_pos = max(worst_pos, float(np.abs(poses[name][:3, 3] - frames[i, j, :3, 3]).max()))
            worst_rot = max(worst_rot, float(np.abs(poses[name][:3, :3] - frames[i, j, :3, :3]).max()))
    # SAPIEN stores poses in float32: 1e-6 m is the bar, rotation entries to float32 precision.
    assert worst_pos < 1e-6, worst_pos
    assert worst_rot < 1e-5, worst_rot


def test_tcp_of_cell_matches_kinematics_at_home():
    cell = Cell(CellConfig(obstacle=None))
    state = cell.reset(3)
    assert np.allclose(state.tcp_pose[:3, 3], zu3.HOME_TCP, atol=1e-6)
    assert np.allclose(state.tcp_pose, kinematics.tcp_pose(zu3.HOME_Q), atol=1e-5)


def _place_obstacle(cell: Cell, position, yaw: float = 0.0) -> None:
    q = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    cell.obstacle.set_pose(sapien.Pose(list(position), q))


def _freeze_obstacle_at(cell: Cell, position) -> None:
    from twin.obstacle import ObstacleMotion

    p = tuple(float(v) for v in position)
    cell.motion = ObstacleMotion(start=p, velocity=(0.0, 0.0, 0.0), low=p, high=p)
    _place_obstacle(cell, p)


def test_obstacle_through_the_gripper_is_a_collision():
    cell = Cell(CellConfig(obstacle="plate"))
    state = cell.reset(0)
    # The plate 3 cm above the TCP cuts through both fingers.
    _freeze_obstacle_at(cell, state.tcp_pose[:3, 3] + np.array([0.0, 0.0, 0.03]))
    state = cell.step(state.qpos, True)
    assert state.collided
    assert state.d_ro_exact == 0.0


def test_obstacle_five_cm_away_gives_d_ro_of_five_cm():
    cell = Cell(CellConfig(obstacle="plate"))
    state = cell.reset(0)
    poses = cell.link_poses()
    tip = cell.robot_key_vertices(poses)[4]  # the left fingertip, lowest key vertex
    half = OBSTACLE_SHAPES["plate"][2] / 2
    # The plate's centre vertex 5 cm straight below the fingertip (top face at tip - 5 cm).
    centre = tip - np.array([0.0, 0.0, 0.05 + half])
    _freeze_obstacle_at(cell, centre)
    state = cell.step(state.qpos, True)
    assert not state.collided
    assert state.d_ro == pytest.approx(0.05, abs=0.002)
    assert state.d_ro_exact <= state.d_ro + 1e-9  # sparse vertices never under-estimate


def test_on_the_3d_rail_d_ro_watches_the_forearm_where_the_paper_six_are_blind():
    # The plate about 6 cm over the forearm and 30 cm from the wrist and the gripper: the 3D rail's height reaches
    # the forearm of an arm reaching for the table, and D_ro must see it there, or the switch to the policy never
    # comes.
    cells = {n: Cell(CellConfig(motion="3d", robot_vertices=n)) for n in (6, None)}
    assert cells[None].config.robot_vertices == 20 and Cell(CellConfig()).config.robot_vertices == 6
    d_ro = {}
    for n, cell in cells.items():
        state = cell.reset(0)
        forearm = cell.link_poses()["link_3"] @ np.array([0.114, 0.0, -0.115, 1.0])
        _freeze_obstacle_at(cell, forearm[:3] + np.array([-0.05, 0.025, 0.125]))
        state = cell.step(state.qpos, True)
        assert not state.collided
        d_ro[n] = state.d_ro
    assert d_ro[None] < 0.12 and d_ro[6] > 0.25


def test_an_episode_starts_its_obstacle_clear_of_the_arm_and_the_1d_2d_worlds_are_the_first_draw():
    from learn.kinematic_cell import KinematicCell
    from twin.obstacle import START_CLEARANCE, home_clearance

    redrawn = 0
    for seed in range(300):
        for motion in ("1d", "2d", "3d"):
            m = sample_motion(motion, np.random.default_rng(seed), "plate")
            assert home_clearance(np.asarray(m.start), "plate") >= START_CLEARANCE
            rng = np.random.default_rng(seed)  # the first draw, as sample_motion makes it
            first = tuple(float(rng.uniform(lo, hi)) if hi > lo else lo for lo, hi in zip(m.low, m.high))
            if motion != "3d":  # never redrawn: the 1D and 2D worlds are those they always were
                assert m.start == first
            redrawn += motion == "3d" and m.start != first
    assert 40 < redrawn < 120  # about a quarter of the 3D starts were too close to the arm
    # Both cells draw the same world from a seed, and in the twin D_ro at the start is that clear too.
    kin = KinematicCell("button_press", 20, motion="3d")
    kin.reset(np.ones(20, bool), np.arange(20))
    twin = Cell(CellConfig(task="button_press", motion="3d"))
    for seed in range(20):
        twin.reset(seed)
        assert np.allclose(twin.motion.start, kin.start[seed]) and np.allclose(twin.motion.velocity, kin.vel[seed])
        assert twin.state().d_ro >= START_CLEARANCE


def test_distance_noise_is_gaussian_with_configured_sigma():
    noisy, exact = Cell(CellConfig(distance_noise=0.01)), Cell(CellConfig())
    sn, se = noisy.reset(5), exact.reset(5)
    samples = []
    for k in range(300):
        q = zu3.HOME_Q + 0.05 * np.sin(0.1 * k)
        sn, se = noisy.step(q, True), exact.step(q, True)
        samples.append(sn.d_ro - se.d_ro)  # same physics, so the difference is D_n alone
    assert np.array_equal(sn.qpos, se.qpos)
    assert abs(np.mean(samples)) < 0.002
    assert np.std(samples) == pytest.approx(0.01, rel=0.15)
    assert noisy.state() is sn  # observing twice draws no new noise


def test_box_box_distance_matches_dense_sampling():
    rng = np.random.default_rng(1)
    for _ in range(20):
        pa, pb = np.eye(4), np.eye(4)
        pa[:3, :3] = rotvec_to_matrix(rng.normal(size=3))
        pb[:3, :3] = rotvec_to_matrix(rng.normal(size=3))
        pb[:3, 3] = rng.normal(size=3) * 0.3
        ha, hb = rng.uniform(0.01, 0.1, 3), rng.uniform(0.01, 0.1, 3)
        d = box_box_distance(pa[None], ha[None], pb[None], hb[None])[0]
        # Dense samples on A's surface against B analytically: an upper bound that converges to d.
        s = rng.uniform(-1, 1, size=(20000, 3))
        axis = rng.integers(3, size=20000)
        s[np.arange(20000), axis] = np.sign(s[np.arange(20000), axis])
        pts = (s * ha) @ pa[:3, :3].T + pa[:3, 3]
        local = (pts - pb[:3, 3]) @ pb[:3, :3]
        sampled = np.linalg.norm(np.maximum(np.abs(local) - hb, 0), axis=1).min()
        assert d <= sampled + 1e-9
        if d > 0:
            assert sampled - d < 0.01


def test_obstacle_motion_stays_on_its_rail_at_5_to_10_cm_per_s():
    for motion in ("1d", "2d", "3d"):
        for seed in range(20):
            m = sample_motion(motion, np.random.default_rng(seed))
            speed = np.linalg.norm(m.velocity)
            assert 0.05 <= speed <= 0.10
            path = m.position(np.linspace(0, 60, 2001))
            assert np.all(path >= np.asarray(m.low) - 1e-12) and np.all(path <= np.asarray(m.high) + 1e-12)
            if motion == "1d":
                assert np.ptp(path[:, 0]) == 0 and np.ptp(path[:, 2]) == 0
                assert np.ptp(path[:, 1]) > 0.7  # it travels the rail and turns back


@pytest.mark.parametrize("task", sorted(TASKS))
def test_each_task_starts_unsolved_in_the_target_region(task):
    cell = Cell(CellConfig(task=task, obstacle=None))
    for seed in range(5):
        state = cell.reset(seed)
        assert not state.success
        assert state.stage == Stage.APPROACHING
        x, y = state.target_pose[:2, 3]
        assert 0.33 <= x <= 0.47 and -0.22 <= y <= 0.22


@pytest.mark.parametrize("task", sorted(TASKS))
def test_locate_lays_a_fixture_out_around_its_target_as_first_seen(task):
    """A twin of a real cell (no seed) laid out from one sighting of the target at rest has the world's grasp and
    goal: the fixture's base moves with it, the job (pick_place's place area) stays the twin's own."""
    world, twin = Cell(CellConfig(task=task, obstacle=None)), Cell(CellConfig(task=task, obstacle=None))
    for seed in (3, 11):
        world.reset(seed)
        twin.reset(0)
        far = np.linalg.norm(twin.task.grasp_pose()[:3, 3] - world.task.grasp_pose()[:3, 3])
        assert far > 0.01  # seed 0's layout is not the world's
        twin.locate(world.task.target_pose())
        assert np.allclose(twin.task.grasp_pose(), world.task.grasp_pose(), atol=1e-5)
        assert not twin.task.success()
        if task != "pick_place":
            assert twin.task.progress() == pytest.approx(world.task.progress(), abs=1e-5)
            assert np.allclose(twin.task.goal_position(), world.task.goal_position(), atol=1e-5)
    with pytest.raises(ConfigError, match="4x4"):
        twin.locate(np.eye(3))


def test_a_hidden_button_is_no_higher_than_the_fingertips_over_its_cap():
    from planning.transforms import down_pose
    from twin.tasks import FINGERTIP_BELOW_TCP, ButtonPress

    cell = Cell(CellConfig(task="button_press", obstacle=None))
    cell.reset(4)
    button, target = cell.task, cell.task.target_pose()
    top = button.top.copy()

    def tcp(dx, fingertip_z):
        return down_pose(top + np.array([dx, 0.0, fingertip_z - top[2] + FINGERTIP_BELOW_TCP]), 0.0)

    pressed = button.touched_pose(tcp(0.005, top[2] - 0.009), target)
    assert pressed[2, 3] == pytest.approx(top[2] - 0.009) and np.allclose(pressed[:2, 3], target[:2, 3])
    deepest = button.touched_pose(tcp(0.0, top[2] - 0.05), target)
    assert deepest[2, 3] == pytest.approx(ButtonPress.TOP_Z - ButtonPress.TRAVEL)
    assert button.touched_pose(tcp(0.0, top[2] + 0.002), target) is None  # above the cap: proves nothing
    assert button.touched_pose(tcp(ButtonPress.CAP_RADIUS + 0.003, top[2] - 0.009), target) is None  # beside it
    assert Cell(CellConfig(task="cube_push", obstacle=None)).task.touched_pose(tcp(0, 0), target) is None


def test_unknown_names_list_the_valid_ones():
    with pytest.raises(UnknownNameError, match="pick_place"):
        CellConfig(task="pick")
    with pytest.raises(UnknownNameError, match="plate-large"):
        CellConfig(obstacle="disc")
    with pytest.raises(UnknownNameError, match="2d"):
        CellConfig(motion="4d")
    with pytest.raises(ConfigError, match="square"):
        CellConfig(obstacle_vertices=8)
    with pytest.raises(ConfigError, match="unknown cell config keys"):
        CellConfig.from_dict({"task": "pick_place", "tsak": 1})


def test_step_rejects_bad_commands():
    cell = Cell(CellConfig(obstacle=None))
    with pytest.raises(ConfigError, match="reset"):
        cell.step(np.zeros(6), True)
    cell.reset(0)
    with pytest.raises(ConfigError, match="6 finite"):
        cell.step(np.full(6, np.nan), True)


_TRAJECTORY_SCRIPT = """
import hashlib, json, sys
import numpy as np
from twin.cell import Cell, CellConfig
from learn.episodes import planner_observation
from planning.scripted import ScriptState, scripted_step
from planning.kinematics import ik_tcp_nearest
task = sys.argv[1]
cell = Cell(CellConfig(task=task, obstacle="plate", motion="2d", distance_noise=0.005))
h = hashlib.sha256()
for seed in (11, 12):
    s = cell.reset(seed); script = ScriptState(); q = s.qpos
    for _ in range(40):
        script, goal, grip, _ = scripted_step(task, script, planner_observation(s), 0.037)
        r = ik_tcp_nearest(goal, q)
        q = r.q if r.reachable else q
        s = cell.step(q, grip)
        for a in (s.qpos, s.tcp_pose, s.target_pose, s.obstacle_pose, np.array([s.d_ro, s.d_ro_exact, s.progress])):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
print(h.hexdigest())
"""


@pytest.mark.parametrize("task", ["pick_place", "drawer_open"])
def test_same_seed_same_commands_bit_identical_in_two_fresh_processes(task):
    digests = {subprocess.run([sys.executable, "-c", _TRAJECTORY_SCRIPT, task], capture_output=True, text=True,
                              check=True).stdout.strip() for _ in range(2)}
    assert len(digests) == 1 and len(next(iter(digests))) == 64


def test_a_reused_cell_replays_an_episode_exactly():
    a, b = Cell(CellConfig(task="cube_push")), Cell(CellConfig(task="cube_push"))
    a.reset(1)
    for _ in range(10):
        a.step(zu3.HOME_Q + 0.02, False)
    sa, sb = a.reset(4), b.reset(4)
    for _ in range(10):
        sa, sb = a.step(zu3.HOME_Q - 0.02, False), b.step(zu3.HOME_Q - 0.02, False)
    assert np.array_equal(sa.qpos, sb.qpos) and np.array_equal(sa.target_pose, sb.target_pose)


def test_urdf_is_well_formed_and_matches_the_facts(tmp_path):
    import xml.etree.ElementTree as ET

    from twin.robot import write_urdf

    root = ET.parse(write_urdf(tmp_path / "zu3.urdf")).getroot()
    joints = {j.get("name"): j for j in root.findall("joint")}
    for spec in zu3.JOINTS:
        j = joints[spec.name]
        xyz = [float(v) for v in j.find("origin").get("xyz").split()]
        assert np.allclose(xyz, spec.xyz)
        assert float(j.find("limit").get("lower")) == spec.lower
    stroke = sum(float(joints[n].find("limit").get("upper")) for n in ("finger_left_joint", "finger_right_joint"))
    assert stroke == pytest.approx(zu3.GRIPPER_STROKE)


def test_the_fixtures_are_the_stage_machines_tasks():
    """twin.tasks builds, planning.stages names: the same tasks in the same order, grabbing where it grabs."""
    from planning.stages import GRASP_TASKS, TASK_NAMES
    from twin.tasks import TASKS

    assert tuple(TASKS) == TASK_NAMES
    assert {name for name, cls in TASKS.items() if cls.grasp} == set(GRASP_TASKS)
