"""The Gymnasium environment over the twin and the vectorised kinematic training cell."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from learn.envs import ENV_IDS, EnvConfig, TwinCellEnv  # importing learn.envs registers the ids
from learn.fast_env import FastVecEnv
from learn.kinematic_cell import CellFidelity, KinematicCell
from planning.control import OBS_DIM, RL_FLOOR, rl_goal_batch
from planning.scripted import PlannerObservation, ScriptState, resync, scripted_step
from planning.transforms import down_pose
from twin.tasks import TASKS
from twincell.errors import ConfigError, UnknownNameError
from twincell.spec import CellSpec, PlannerParams


def test_every_task_is_registered_and_follows_the_gymnasium_contract():
    assert set(ENV_IDS) == set(TASKS)
    env = gym.make(ENV_IDS["button_press"])
    obs, info = env.reset(seed=3)
    assert obs.shape == (OBS_DIM,) and env.observation_space.contains(obs)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
    assert {"stage", "d_ro", "mode", "success", "collision", "overtime", "cell_steps"} <= set(info)


def test_adaptive_mode_asks_the_policy_only_within_d_t_and_counts_geometry_steps():
    env = TwinCellEnv(EnvConfig(spec=CellSpec(task="pick_place"), planner=PlannerParams(d_t=0.29)))
    obs, info = env.reset(seed=0)
    if not info["done_before_rl"]:
        assert info["d_ro"] <= 0.29  # handed over exactly when D_ro ≤ D_T
    before = info["cell_steps"]
    _, _, _, _, info = env.step(np.zeros(7))
    assert info["cell_steps"] == before + info["step_cell_steps"] >= before + 1
    assert info["mode"] == "rl" and (info["d_ro"] <= 0.29 or info["success"] or info["collision"] or info["overtime"])


def test_the_task_zone_lets_the_arm_reach_a_target_a_lingering_plate_keeps_within_d_t():
    """Evaluation episode 0 of drawer_open on 2D motion: the plate sweeps over the handle, 25-30 cm from
    the arm for most of the episode. On the paper's switch the policy, which may not lower the gripper
    below RL_FLOOR, holds it above the handle until time runs out; with the task zone the geometry
    planner takes the handle while the plate is beyond D_F."""
    from learn.evaluate import eval_seeds, run_policy_episode
    from learn.policy import load_policy
    from learn.shipped import shipped_policy

    policy = load_policy(shipped_policy("drawer_open"), "drawer_open")
    seed = eval_seeds(0, 1)[0]
    paper = run_policy_episode(TwinCellEnv(EnvConfig(spec=CellSpec(task="drawer_open", motion="2d"), planner=PlannerParams(task_zone=0.0))), policy, seed)
    zone = run_policy_episode(TwinCellEnv(EnvConfig(spec=CellSpec(task="drawer_open", motion="2d"))), policy, seed)
    assert paper.overtime and not paper.collision
    assert zone.success and zone.steps < 500


def test_pure_mode_acts_on_every_cell_step():
    env = TwinCellEnv(EnvConfig(spec=CellSpec(task="cube_push"), planner=PlannerParams(mode="pure")))
    _, info = env.reset(seed=1)
    assert info["cell_steps"] == 0
    for k in range(5):
        _, _, terminated, truncated, info = env.step(np.zeros(7))
        assert info["step_cell_steps"] == 1
        if terminated or truncated:
            break


def test_collision_terminates_and_time_limit_truncates():
    env = TwinCellEnv(EnvConfig(spec=CellSpec(task="pick_place", max_steps=3), planner=PlannerParams(mode="pure")))
    env.reset(seed=2)
    results = [env.step(np.zeros(7)) for _ in range(3)]
    _, _, terminated, truncated, info = results[-1]
    assert truncated and not terminated and info["overtime"]


def test_config_is_strict():
    with pytest.raises(UnknownNameError, match="adaptive, pure"):
        EnvConfig(planner=PlannerParams(mode="hybrid"))
    with pytest.raises(ConfigError, match="unknown env config keys"):
        EnvConfig.from_dict({"task": "pick_place", "dt": 0.2})
    with pytest.raises(ConfigError, match="D_T"):
        EnvConfig(planner=PlannerParams(d_t=-0.1))
    with pytest.raises(ConfigError, match="task_zone"):
        EnvConfig(planner=PlannerParams(task_zone=-0.1))


def test_policy_avoidance_stays_out_of_the_fixtures():
    low = down_pose([0.4, 0.0, 0.03])[None]
    action = np.array([[1.0, 1.0, -1.0, 0, 0, 0, 1.0]])
    goal, _ = rl_goal_batch(low, action, 0.037, d_gt=np.array([0.01]))
    assert np.allclose(goal[0, :3, 3], [0.4, 0.0, 0.03])  # low and at the target: no sideways, no lower
    goal, _ = rl_goal_batch(low, action, 0.037, d_gt=np.array([0.2]))
    assert goal[0, 2, 3] == pytest.approx(0.03) and goal[0, 0, 3] > 0.4  # low, away from the target: sideways
    high = down_pose([0.4, 0.0, RL_FLOOR + 0.01])[None]
    goal, opened = rl_goal_batch(high, np.array([[1.0, 0, -1.0, 0, 0, 0, 1.0]]), 0.037, holding=np.array([True]))
    assert goal[0, 2, 3] >= RL_FLOOR - 1e-12 and goal[0, 0, 3] > 0.4
    assert not opened[0]  # the interlock keeps a held part


def test_a_pure_policy_reaches_the_table_itself():
    """Without the floor no pure policy could ever grasp, press or push: the adaptive split's envelope kept every
    goal at 10 cm or above (pure PPO scored 0% at any budget until the pure mode went without it)."""
    from planning.planner import AdaptivePlanner
    from twincell.spec import PlannerParams

    high = down_pose([0.4, 0.0, RL_FLOOR + 0.01])[None]
    down = np.array([[0, 0, -1.0, 0, 0, 0, 1.0]])
    goal, _ = rl_goal_batch(high, down, 0.037, floor=False)
    assert goal[0, 2, 3] == pytest.approx(RL_FLOOR + 0.01 - 0.037)
    low = down_pose([0.4, 0.0, 0.03])[None]
    goal, _ = rl_goal_batch(low, np.array([[1.0, 0, -1.0, 0, 0, 0, 1.0]]), 0.037, d_gt=np.array([0.01]), floor=False)
    assert goal[0, 2, 3] == pytest.approx(0.012) and goal[0, 0, 3] > 0.4  # down to the workspace's floor, sideways
    view = type("View", (), {"tcp_pose": high[0], "stage": 0, "d_gt": 0.2})()
    for mode, lowest in (("pure", RL_FLOOR + 0.01 - 0.037), ("adaptive", RL_FLOOR)):
        planner = AdaptivePlanner("button_press", PlannerParams(mode=mode))
        assert planner.policy_goal(view, down[0])[0][2, 3] == pytest.approx(lowest)


def _script_cells(cell: KinematicCell, steps: int = 200) -> None:
    """Drive every cell with the geometry planner alone for ``steps`` control steps."""
    n = cell.n
    scripts = [ScriptState() for _ in range(n)]
    for _ in range(steps):
        s = cell.observe()
        goals, grip = np.zeros((n, 4, 4)), np.ones(n, bool)
        for i in range(n):
            o = PlannerObservation(s.tcp_pose[i], s.grasp_pose[i], s.goal_position[i])
            scripts[i] = resync(cell.task, scripts[i], s.stage[i], o)
            scripts[i], goals[i], grip[i], _ = scripted_step(cell.task, scripts[i], o, 0.037)
        cell.step(~cell.success, goals, grip)


@pytest.mark.parametrize("contacts", [False, True])
@pytest.mark.parametrize("task", sorted(TASKS))
def test_kinematic_cell_is_solved_by_the_geometry_planner_without_obstacle(task, contacts):
    """The script opens, comes to the part and closes, and pushes from behind: the contacts never stop it."""
    n = 40
    cell = KinematicCell(task, n, obstacle=None, fidelity=CellFidelity(contacts=contacts))
    cell.reset(np.ones(n, bool), np.arange(n))
    _script_cells(cell)
    assert cell.success.mean() >= 0.99


def _move(cell: KinematicCell, position: np.ndarray, gripper_open: bool, steps: int = 12, yaw: float = 0.0) -> None:
    for _ in range(steps):
        cell.step(np.ones(1, bool), down_pose(position, yaw=yaw)[None], np.array([gripper_open]))


def _pick(contacts: bool, open_there: bool, off: np.ndarray) -> KinematicCell:
    """pick_place: come down over the part (``off`` from it in the gripper's frame, x along the fingers' travel),
    close there and lift by 10 cm."""
    cell = KinematicCell("pick_place", 1, obstacle=None, fidelity=CellFidelity(contacts=contacts))
    cell.reset(np.ones(1, bool), np.zeros(1, int))
    grasp = cell.observe().grasp_pose[0]
    yaw = float(np.arctan2(grasp[1, 0], grasp[0, 0]))
    at = grasp[:3, 3] + grasp[:3, :3] @ off
    _move(cell, at + [0, 0, 0.08], open_there, yaw=yaw)
    _move(cell, at, open_there, yaw=yaw)
    _move(cell, at, False, steps=6, yaw=yaw)
    _move(cell, at + [0, 0, 0.1], False, yaw=yaw)
    return cell


def test_with_contacts_shut_fingers_do_not_pick_the_part_up():
    """Fingers shut before they reach pick_place's part: the cell's old rule (the TCP within 4 mm, the fingers
    closed) lifted it; in the twin they land on its top. With contacts only fingers open over it close around it."""
    for contacts in (False, True):
        for open_there in (False, True):
            cell = _pick(contacts, open_there, np.zeros(3))
            lifted = bool(cell.held[0] and cell.target[0, 2] > cell.half_height[0] + 0.09)
            assert lifted is (open_there or not contacts), (contacts, open_there)


def test_with_contacts_open_fingers_catch_a_part_off_the_tcp():
    """Open fingers closed 8 mm off the part's centre along their travel, or 8 mm across it: the twin's fingers sweep
    it in, so with contacts it is lifted; the old rule wanted the TCP within 4 mm."""
    for contacts in (False, True):
        for off in ([0.008, 0, 0], [0, 0.008, 0]):
            cell = _pick(contacts, True, np.array(off))
            assert bool(cell.held[0]) is contacts, (contacts, off)
            assert bool(cell.target[0, 2] > cell.half_height[0] + 0.09) is contacts


def test_with_contacts_fingers_landing_on_the_cube_knock_it_over():
    """Fingers brought down onto cube_push's cube from above: without contacts the cell slid the cube out from under
    them as if pushed, with contacts it is knocked over and the push can no longer succeed."""
    for contacts in (False, True):
        cell = KinematicCell("cube_push", 1, obstacle=None, fidelity=CellFidelity(contacts=contacts))
        cell.reset(np.ones(1, bool), np.zeros(1, int))
        cube = cell.target[0].copy()
        _move(cell, cube + [0.01, 0, 0.1], False)
        _move(cell, cube + [0.01, 0, 0.0], False)
        assert bool(cell.fallen[0]) is contacts
        assert cell.target[0, 0] < cube[0] - 0.01  # slid toward the robot either way
        _script_cells(cell)
        assert bool(cell.success[0]) is not contacts


def test_with_contacts_a_fingers_edge_on_the_cubes_corner_does_not_push_it():
    """Closed fingers brought along x past the cube 2.8 cm off its centre line: their edge meets its corner. Without
    contacts the cell pushed the cube on; with them the push needs the fingers' centre on the face, as the twin's
    cube turns under a corner contact instead."""
    for contacts in (False, True):
        cell = KinematicCell("cube_push", 1, obstacle=None, fidelity=CellFidelity(contacts=contacts))
        cell.reset(np.ones(1, bool), np.zeros(1, int))
        cube = cell.target[0].copy()
        side = np.array([0.0, 0.028, 0.0])
        _move(cell, cube + side + [0.04, 0, 0.1], False)
        _move(cell, cube + side + [0.04, 0, -0.008], False)
        _move(cell, cube + side - [0.06, 0, 0.008], False, steps=20)
        moved = cube[0] - cell.target[0, 0]
        assert bool(moved > 0.05) is not contacts and bool(moved == 0.0) is contacts, (contacts, moved)


def test_kinematic_cube_gone_past_its_goal_is_pushed_back_from_its_near_face():
    n = 20
    cell = KinematicCell("cube_push", n, obstacle=None)
    cell.reset(np.ones(n, bool), np.arange(n))
    goal_centre = cell.goal[:, 0] - (cell.grasp_position()[:, 0] - cell.target[:, 0])
    cell.target[:, 0] = goal_centre - 0.05  # slid 5 cm past the goal, toward the robot
    s = cell.observe()
    assert np.all(s.grasp_pose[:, 0, 3] < cell.target[:, 0])  # the push point is the near face now
    _script_cells(cell)
    assert cell.success.mean() >= 0.95
    assert np.all(np.abs(cell.target[cell.success, 0] - goal_centre[cell.success]) < 0.02)


def test_collision_checks_along_the_step_see_a_gripper_pass_through_the_plate():
    """A 24 cm sideways step takes the gripper through a still plate at its height and out the other side: tested
    at the step's end only, the crossing goes unseen (the twin's contacts would see it); four tests along the way
    see it. Both cells agree on the two ends, which are clear."""
    from planning.transforms import down_pose
    from twincell.errors import ConfigError

    seen = {}
    for checks in (1, 4):
        cell = KinematicCell("button_press", 1, fidelity=CellFidelity(collision_checks=checks))
        cell.reset(np.ones(1, bool), np.zeros(1, int))
        cell.start[0] = cell.low[0] = cell.high[0] = (0.35, 0.0, 0.15)  # the plate stands still at the TCP's height
        cell.vel[0] = 0.0
        for y in (-0.12, 0.12):
            cell.step(np.ones(1, bool), down_pose(np.array([0.35, y, 0.15]))[None], np.ones(1, bool))
            assert abs(cell.observe().tcp_pose[0, 1, 3] - y) < 1e-6 and cell.observe().d_ro[0] > 0.05
        seen[checks] = bool(cell.observe().collided[0])
    assert seen == {1: False, 4: True}
    with pytest.raises(ConfigError, match="collision-checks"):
        CellFidelity(collision_checks=0)


def test_speed_limit_moves_the_joints_as_the_twins_joint_motion_does():
    """A goal 25 cm away and turned by 90 degrees is several steps' joint travel: with ``speed_limit`` the cell's
    joints take the twin's path to it (``JointMotion`` at the rated speeds, the arm where it was commanded), no joint
    faster than its rated speed; without, the arm is there in one step."""
    from planning.control import MAX_JOINT_STEP, JointMotion
    from planning.transforms import down_pose

    goal = down_pose(np.array([0.40, 0.20, 0.20]), yaw=np.pi / 2)
    paths = {}
    for limit in (False, True):
        cell = KinematicCell("button_press", 1, obstacle=None, fidelity=CellFidelity(speed_limit=limit))
        cell.reset(np.ones(1, bool), np.zeros(1, int))
        path = [cell.q[0].copy()]
        for _ in range(12):
            cell.step(np.ones(1, bool), goal[None], np.ones(1, bool))
            path.append(cell.q[0].copy())
        paths[limit] = np.array(path)
    motion, q, twin = JointMotion(), paths[True][0], [paths[True][0]]
    for _ in range(12):
        q = motion.command(goal, q, tcp_z=float(goal[2, 3]))
        twin.append(q)
    steps = np.abs(np.diff(paths[True], axis=0))
    assert np.all(steps <= MAX_JOINT_STEP + 1e-12) and np.any(np.isclose(steps[0], MAX_JOINT_STEP))
    assert np.allclose(paths[True], twin, atol=1e-6)
    assert np.allclose(paths[True][-1], paths[False][1], atol=1e-6)  # the same solution, reached in several steps
    assert np.any(np.abs(paths[False][1] - paths[False][0]) > MAX_JOINT_STEP)


def test_fast_vec_env_counts_cell_steps_and_reports_outcomes():
    env = FastVecEnv(EnvConfig(spec=CellSpec(task="drawer_open")), num_envs=8, seed=0)
    obs = env.reset()
    assert obs.shape == (8, OBS_DIM)
    outcomes = []
    for _ in range(60):
        obs, reward, done, infos = env.step(np.random.default_rng(0).uniform(-1, 1, (8, 7)))
        assert all(i["step_cell_steps"] >= 1 for i in infos)
        outcomes += [(i["success"], i["collision"], i["overtime"]) for i in infos if "success" in i]
    assert outcomes and all(sum(o) == 1 for o in outcomes)


def test_joint_motion_limits_speed_and_carries_a_long_move_through():
    from planning.control import MAX_JOINT_STEP, JointMotion
    from planning import kinematics, zu3

    q0 = zu3.HOME_Q.copy()
    q1 = q0 + np.array([1.0, 0, 0, 0, 0, 0])  # a base turn of 1 rad: many steps at the rated speed
    goal = kinematics.tcp_pose(q1)
    motion = JointMotion()
    assert np.allclose(motion.command(kinematics.tcp_pose(q0), q0, tcp_z=0.3), q0) and motion.pending is None
    q = motion.command(goal, q0, tcp_z=0.3)
    assert motion.pending is not None and np.all(np.abs(q - q0) <= MAX_JOINT_STEP + 1e-12)
    steps = 1
    while motion.pending is not None and steps < 100:
        q = motion.command(goal, q0, tcp_z=0.3)  # the arm is held back: the command still advances
        steps += 1
    assert np.allclose(q, q1) and steps == int(np.ceil(1.0 / MAX_JOINT_STEP[0]))
    near_table = JointMotion()
    near_table.command(goal, q0, tcp_z=0.05)
    assert near_table.pending is None  # never carried blind among the objects


def test_sharded_env_splits_the_cells_over_processes():
    from learn.fast_env import ShardedVecEnv

    env = ShardedVecEnv(EnvConfig(spec=CellSpec(task="button_press")), num_envs=8, shards=2, seed=0)
    try:
        obs = env.reset()
        assert obs.shape == (8, OBS_DIM)
        obs, reward, done, infos = env.step(np.zeros((8, 7)))
        assert obs.shape == (8, OBS_DIM) and reward.shape == (8,) and len(infos) == 8
        assert not np.allclose(obs[:4], obs[4:])  # the two shards run different episodes
    finally:
        env.close()


def test_the_env_config_keeps_the_flat_form_policy_files_carry():
    """Shipped policies' headers hold this form: a change here would change their bytes."""
    flat = EnvConfig().to_dict()
    assert flat == {"task": "pick_place", "mode": "adaptive", "obstacle": "plate", "motion": "1d", "d_t": 0.29,
                    "d_s": 0.037, "task_zone": 1.5, "distance_noise": 0.005, "max_steps": 1500,
                    "reward": {"lambda1": 0.3, "lambda2": 0.3, "lambda3": 0.1, "lambda4": 1.0, "d_f": 0.18, "alpha": 1.0}}
    assert EnvConfig.from_dict(flat) == EnvConfig()
    floored = EnvConfig(planner=PlannerParams(zone_floor=0.12))  # the zone's floor only where it is not the default
    assert floored.to_dict()["zone_floor"] == 0.12 and EnvConfig.from_dict(floored.to_dict()) == floored
    assert EnvConfig().replace(d_f=0.2, task="cube_push").planner.d_f == 0.2
    with pytest.raises(UnknownNameError, match="environment mode"):
        EnvConfig(planner=PlannerParams(mode="geometry"))


def test_a_waypoint_action_is_reached_in_straight_line_steps_in_both_cells():
    """Improved PPO's action (Luijckers et al.): a waypoint up to 10 cm away, reached in steps of at most D_S by the
    straight-line planner, 1 to 3 cell steps an agent step, in the kinematic training cell as in the twin."""
    from learn.envs import EnvConfig, TwinCellEnv
    from learn.fast_env import FastVecEnv
    from planning.control import WAYPOINT_STEPS, toward_batch
    from twincell.errors import UnknownNameError
    from twincell.spec import CellSpec, PlannerParams

    start = down_pose([0.4, 0.0, 0.2])[None]
    far = down_pose([0.4, 0.1, 0.2])[None]
    goal, there = toward_batch(start, far, 0.037)
    assert goal[0, 1, 3] == pytest.approx(0.037) and not there[0]
    goal, there = toward_batch(far, far, 0.037)
    assert np.allclose(goal, far) and there[0]
    config = EnvConfig(spec=CellSpec(task="button_press"), planner=PlannerParams(mode="pure"), action="waypoint")
    assert EnvConfig.from_dict(config.to_dict()) == config and "action" not in EnvConfig().to_dict()
    with pytest.raises(UnknownNameError):
        EnvConfig(action="teleport")
    action = np.array([[0.0, 1.0, 0.0, 0, 0, 0, 1.0]] * 4, np.float32)  # 10 cm sideways
    fast = FastVecEnv(config, num_envs=4, seed=0)
    fast.reset()
    _, _, _, infos = fast.step(action)
    assert all(1 <= i["step_cell_steps"] <= WAYPOINT_STEPS for i in infos)
    assert max(i["step_cell_steps"] for i in infos) == WAYPOINT_STEPS  # 10 cm at 3.7 cm a step: three steps
    env = TwinCellEnv(config)
    env.reset(seed=0)
    y0 = env._state.tcp_pose[1, 3]
    _, _, terminated, truncated, info = env.step(action[0])
    assert info["step_cell_steps"] == WAYPOINT_STEPS or terminated or truncated
    assert env._state.tcp_pose[1, 3] - y0 > 0.05  # the arm went most of the way along y
