"""The session's cores without a bus: the plant, the twin and the planner on each other's messages."""

import numpy as np
import pytest

from capture.cores.convert import from_matrix, image_array, matrix
from capture.cores.perception import PerceptionCore
from capture.cores.plant import PlantConfig, PlantCore, camera_tick
from capture.cores.planner import PlannerConfig, PlannerCore
from capture.cores.twin_update import TwinConfig, TwinCore
from capture.messages import EpisodeOutcome, PlannerMode, RawImage, TwinState
from learn.envs import TRAIN_SEED_LIMIT
from twincell.spec import CellSpec, PlannerParams

SEED = TRAIN_SEED_LIMIT + 1  # an evaluation seed: button_press succeeds in 49 steps


def _by(outputs):
    return {o.suffix: o for o in outputs}


def _direct(state, step) -> TwinState:
    """A twin state that is exactly the plant's own state."""
    return TwinState(step=step, tcp_pose=matrix(state.tcp_pose), grasp_pose=matrix(state.grasp_pose),
                     target_pose=matrix(state.target_pose), goal_position=state.goal_position.tolist(),
                     has_obstacle=True, obstacle_pose=matrix(state.obstacle_pose), d_ro=state.d_ro, d_gt=state.d_gt,
                     d_gp=state.d_gp, stage=state.stage, target_seen=True)


def test_camera_ticks_at_12_of_20_hz():
    ticks = [k for k in range(20) if camera_tick(k, 12.0)]
    assert ticks[:7] == [0, 2, 4, 5, 7, 9, 10] and len(ticks) == 12


def test_planner_core_on_the_plant_reproduces_the_training_environment():
    """The live planner is the code evaluation runs: fed the plant's state, it makes the same episode."""
    import dataclasses

    from learn.envs import EnvConfig, TwinCellEnv
    from learn.evaluate import run_policy_episode
    from learn.policy import load_policy
    from learn.shipped import shipped_policy
    from twin.cell import Cell

    task = "button_press"
    policy = load_policy(shipped_policy(task), task)
    expected = run_policy_episode(TwinCellEnv(EnvConfig(spec=CellSpec(task=task))), policy, SEED)
    plant = PlantCore(PlantConfig(task=task, camera=False))
    plant.cell = Cell(dataclasses.replace(plant.config.cell_config(), distance_noise=0.005))  # the env's D_n
    planner = PlannerCore(PlannerConfig(task=task), policy=policy)
    out = plant.start_episode(0, SEED)
    planner.start_episode(out[0].message, 0)
    modes = set()
    while not plant.done:
        robot = _by(out)["robot/state"]
        decision, command = planner.decide((_direct(plant.state, robot.message.step), 1), (robot.message, robot.sequence))
        modes.add(decision.message.mode)
        out = plant.step(command.message, command.sequence)
    assert plant.outcome == EpisodeOutcome.EPISODE_OUTCOME_SUCCESS and expected.success
    assert plant.state.step == expected.steps
    assert {PlannerMode.PLANNER_MODE_GEOMETRY, PlannerMode.PLANNER_MODE_RL} <= modes


def test_twin_fed_true_poses_agrees_with_the_plant():
    """The twin never reads the plant's state, only its messages; on true poses it sees what the plant does."""
    plant = PlantCore(PlantConfig(task="pick_place", camera=False))
    twin = TwinCore(TwinConfig(task="pick_place", source="truth", distance_noise=0.0))
    planner = PlannerCore(PlannerConfig(planner=PlannerParams(mode="geometry"), task="pick_place"))
    out = plant.start_episode(0, SEED)
    twin.start_episode(out[0].message, 0)
    planner.start_episode(out[0].message, 0)
    stages = set()
    for _ in range(400):
        by = _by(out)
        robot = (by["robot/state"].message, by["robot/state"].sequence)
        state = twin.update(robot, (by["plant/truth"].message, by["plant/truth"].sequence))[0].message
        s = plant.state
        assert state.stage == s.stage
        assert abs(state.d_gt - s.d_gt) < 1e-5
        assert np.abs(from_matrix(state.tcp_pose) - s.tcp_pose).max() < 1e-5
        assert abs(state.d_ro - s.d_ro) < 2e-3  # fingers are set from the width alone
        assert [i.topic.split("/", 2)[2] for i in state.header.inputs] == ["robot/state", "plant/truth"]
        stages.add(state.stage)
        _, command = planner.decide((state, 1), robot)
        out = plant.step(command.message, command.sequence)
        if plant.done:
            break
    assert stages == {1, 2, 3}  # the grab was seen by the twin, from the gripper's width


def test_plant_is_deterministic_and_names_the_command_it_executed():
    from capture.messages import RobotCommand

    def run():
        plant = PlantCore(PlantConfig(task="drawer_open", camera=False))
        out, logs = plant.start_episode(0, 5), []
        q = plant.state.qpos + 0.01
        for k in range(5):
            command = RobotCommand(for_step=k, joint_targets=q.tolist(), gripper_open=True)
            out = plant.step(command if k != 2 else None, 10 + k)
            logs.append(_by(out)["robot/state"].message.SerializeToString())
        return logs, out

    a, out = run()
    b, _ = run()
    assert a == b
    state = _by(out)["robot/state"].message
    assert state.executed_command and state.header.inputs[0].sequence == 14


def test_plant_refuses_a_command_for_another_step():
    from capture.messages import RobotCommand

    plant = PlantCore(PlantConfig(task="button_press", camera=False))
    plant.start_episode(0, 1)
    out = plant.step(RobotCommand(for_step=3, joint_targets=[0.0] * 6), 1)
    assert not _by(out)["robot/state"].message.executed_command
    out = plant.step(RobotCommand(for_step=1, joint_targets=[float("nan")] * 6), 2)
    assert not _by(out)["robot/state"].message.executed_command


def test_planner_holds_on_a_halt_and_until_the_target_is_seen():
    plant = PlantCore(PlantConfig(task="pick_place", camera=False))
    planner = PlannerCore(PlannerConfig(planner=PlannerParams(mode="geometry"), task="pick_place"))
    out = plant.start_episode(0, 3)
    planner.start_episode(out[0].message, 0)
    robot = _by(out)["robot/state"]
    state = _direct(plant.state, 0)
    state.halt, state.halt_reason = True, "1 unknown object(s) in the workspace"
    decision, command = planner.decide((state, 1), (robot.message, robot.sequence))
    assert decision.message.mode == PlannerMode.PLANNER_MODE_HALT and command.message.hold
    assert decision.message.halt_reason.startswith("1 unknown")
    assert np.allclose(command.message.joint_targets, robot.message.joint_positions)
    state = _direct(plant.state, 0)
    state.target_seen = False
    decision, command = planner.decide((state, 2), (robot.message, robot.sequence))
    assert decision.message.mode == PlannerMode.PLANNER_MODE_HALT and "see the target" in decision.message.halt_reason


def test_the_decision_names_the_switch_distance_in_force():
    """Near the grasp the planner switches at the zone's floor (the task zone) and says so; farther, or with
    task_zone=0 (the paper's rule), at D_T."""
    plant = PlantCore(PlantConfig(task="pick_place", camera=False))
    out = plant.start_episode(0, 3)
    robot = _by(out)["robot/state"]
    for zone, d_gt, d_switch, mode in ((0.15, 0.10, 0.18, PlannerMode.PLANNER_MODE_GEOMETRY),
                                       (0.15, 0.30, 0.29, PlannerMode.PLANNER_MODE_RL),
                                       (0.0, 0.10, 0.29, PlannerMode.PLANNER_MODE_RL)):
        planner = PlannerCore(PlannerConfig(planner=PlannerParams(task_zone=zone, zone_floor=0.18), task="pick_place"))
        planner.start_episode(out[0].message, 0)
        state = _direct(plant.state, 0)
        state.d_gt, state.d_ro = d_gt, 0.25
        decision, _ = planner.decide((state, 1), (robot.message, robot.sequence))
        assert decision.message.d_t == pytest.approx(d_switch) and decision.message.mode == mode
        assert decision.message.task_zone == (d_switch < 0.29)


@pytest.mark.render
def test_perception_core_on_plant_frames(render_available):
    if not render_available:
        pytest.skip("no Vulkan device")
    plant = PlantCore(PlantConfig(task="pick_place"))
    core = PerceptionCore()
    by = _by(plant.start_episode(0, 5))
    frame = [(by[s].message, by[s].sequence) for s in ("camera/color", "camera/depth", "camera/calibration", "tf")]
    stages = list(core.process_stages(0, *frame))
    out = _by(stages[0] + stages[1])
    det = out["perception/detections"].message
    # The obstacle goes out first, on a message of its own that rests on the frame alone.
    assert [o.suffix for o in stages[0]] == ["perception/obstacle"]
    ahead = out["perception/obstacle"].message
    assert [d.label for d in ahead.detections] == ["plate"] and ahead.camera_sequence == det.camera_sequence
    assert ahead.detections[0] == next(d for d in det.detections if d.kind == "obstacle")
    truth = {d.label: from_matrix(d.pose) for d in by["plant/truth"].message.detections}
    found = {d.label: from_matrix(d.pose) for d in det.detections}
    for label, pose in truth.items():
        assert np.linalg.norm(found[label][:3, 3] - pose[:3, 3]) < 0.005
    assert not det.halt and "safety" not in out
    assert [i.topic.split("/", 2)[2] for i in det.header.inputs] == ["camera/color", "camera/depth",
                                                                      "camera/calibration", "tf"]
    # The next frame is tracked from this one's fits, and says so in its inputs; every track_refresh-th
    # frame of the episode is perceived on its own again.
    first = det
    det = _by(core.process(0, *frame))["perception/detections"].message
    assert ("perception/detections", first.header.sequence) in [(i.topic.split("/", 2)[2], i.sequence)
                                                                 for i in det.header.inputs]
    for d in det.detections:
        assert np.linalg.norm(from_matrix(d.pose)[:3, 3] - found[d.label][:3, 3]) < 0.001
    # The obstacle too, on a window around its last fit: that message names the detections it looked from.
    ahead = _by(core.process(0, *frame))["perception/obstacle"].message
    assert ("perception/detections", det.header.sequence) in [(i.topic.split("/", 2)[2], i.sequence)
                                                              for i in ahead.header.inputs]
    assert np.linalg.norm(from_matrix(ahead.detections[0].pose)[:3, 3] - found["plate"][:3, 3]) < 0.001
    for _ in range(core.config.track_refresh - 3):
        core.process(0, *frame)
    det = _by(core.process(0, *frame))["perception/detections"].message
    assert len(det.header.inputs) == 4
    # A frame whose data does not match its size gives a reason, not an exception.
    bad = RawImage()
    bad.CopyFrom(frame[1][0])
    bad.data = bad.data[:-4]
    det = _by(core.process(0, frame[0], (bad, 9), frame[2], frame[3]))["perception/detections"].message
    assert not det.detections and "needs" in det.reason
    assert image_array(frame[0][0]).shape == (480, 640, 3)


def test_twin_carries_the_obstacle_forward_from_its_last_sightings():
    from capture.cores.convert import header
    from capture.messages import Detection, Detections, RobotState

    plant = PlantCore(PlantConfig(task="button_press", camera=False))
    twin = TwinCore(TwinConfig(task="button_press", distance_noise=0.0))
    out = plant.start_episode(0, 4)
    twin.start_episode(out[0].message, 0)
    q = plant.state.qpos.tolist()

    def sighting(t, y):
        pose = np.eye(4)
        pose[:3, 3] = (0.40, y, 0.18)
        return Detections(header=header(1, t, 0), detections=[Detection(label="plate", kind="obstacle",
                                                                         pose=matrix(pose), score=0.9)])

    robot = RobotState(header=header(1, 0.5, 0), joint_positions=q, gripper_width=0.05, gripper_open=True)
    twin.update((robot, 1), (sighting(0.40, 0.10), 1))
    robot.header.stamp = 0.6
    twin.update((robot, 2), (sighting(0.50, 0.11), 2))  # 10 cm/s along y, seen 0.1 s ago
    robot.header.stamp = 0.7
    state = twin.update((robot, 3), None)[0].message
    assert from_matrix(state.obstacle_pose)[1, 3] == pytest.approx(0.13, abs=1e-6)
    assert state.perception_age == pytest.approx(0.2)
    # Realtime: the obstacle ahead of the frame's other detections is the sighting; the older frame's
    # obstacle in the detections is not, and an older sighting never replaces a newer one.
    robot.header.stamp = 0.8
    state = twin.update((robot, 4), (sighting(0.50, 0.11), 2), (sighting(0.70, 0.13), 7))[0].message
    assert [(i.topic.split("/", 2)[2], i.sequence) for i in state.header.inputs] == \
        [("robot/state", 4), ("perception/detections", 2), ("perception/obstacle", 7)]
    assert state.obstacle_seen and from_matrix(state.obstacle_pose)[1, 3] == pytest.approx(0.14, abs=1e-6)
    assert state.perception_age == pytest.approx(0.1)
    robot.header.stamp = 0.9
    state = twin.update((robot, 5), (sighting(0.60, 0.20), 3))[0].message
    assert not state.obstacle_seen and from_matrix(state.obstacle_pose)[1, 3] == pytest.approx(0.15, abs=1e-6)


def test_unknown_blobs_at_the_gripper_or_a_known_part_do_not_halt():
    from capture.perception.core import Detection, PerceptionResult, UnknownObject

    core = PerceptionCore()
    core.start_episode(0)
    target = np.eye(4)
    target[:3, 3] = (0.40, 0.10, 0.015)
    core._last_known["cube"] = target
    gripper = np.eye(4)
    gripper[:3, 3] = (0.30, -0.10, 0.25)  # pointing up: the TCP is 10 cm above the flange

    def blob(x, y, z):
        return UnknownObject(np.array([x, y, z]), np.array([0.04, 0.04, 0.02]), 300, None, 0.0)

    result = PerceptionResult([Detection("plate", np.eye(4), 0.9, 500, "obstacle")],
                              [blob(0.41, 0.11, 0.02), blob(0.30, -0.10, 0.33), blob(0.45, -0.15, 0.02)])
    kept = core._explain_unknown(result, {"gripper_base": gripper}).unknown
    assert [tuple(np.round(u.centroid, 2)) for u in kept] == [(0.45, -0.15, 0.02)]
    # One end of a drawer handle, 10 cm long, shows: its blob's median is 4.5 cm off the handle's place.
    # It looks most like the handle, so it is the handle; the same blob that looks like something else halts.
    handle = np.eye(4)
    handle[:3, 3] = (0.384, -0.073, 0.05)
    core._last_known["drawer_handle"] = handle
    end = UnknownObject(np.array([0.405, -0.113, 0.054]), np.array([0.041, 0.099, 0.016]), 284, "drawer_handle", 0.38)
    other = UnknownObject(end.centroid, end.extent, 284, "switch_lever", 0.38)
    kept = core._explain_unknown(PerceptionResult([], [end, other]), {}).unknown
    assert [u.best_label for u in kept] == ["switch_lever"]


def test_twin_does_not_take_a_target_that_jumps_behind_the_fingers():
    from capture.cores.convert import header
    from capture.messages import Detection, Detections, RobotState
    from planning.kinematics import ik_tcp_nearest
    from planning.transforms import down_pose

    plant = PlantCore(PlantConfig(task="drawer_open", camera=False))
    twin = TwinCore(TwinConfig(task="drawer_open", distance_noise=0.0))
    out = plant.start_episode(0, 4)
    twin.start_episode(out[0].message, 0)
    handle = plant.state.target_pose

    def seen(pose, t):
        return Detections(header=header(1, t, 0), detections=[Detection(label="drawer_handle", kind="target",
                                                                         pose=matrix(pose), score=0.9)])

    def robot_at(tcp_position, t):
        q = ik_tcp_nearest(down_pose(tcp_position), plant.state.qpos).q
        return RobotState(header=header(1, t, 0), joint_positions=q.tolist(), gripper_width=0.05, gripper_open=True)

    far = handle[:3, 3] + np.array([0.0, 0.0, 0.15])
    twin.update((robot_at(far, 0.1), 1), (seen(handle, 0.1), 1))
    jumped = handle.copy()
    jumped[0, 3] -= 0.03  # 3 cm toward the robot: the drawer did not move, the fingers hide the handle
    at = handle[:3, 3] + np.array([0.0, 0.0, 0.01])
    state = twin.update((robot_at(at, 0.2), 2), (seen(jumped, 0.2), 2))[0].message
    assert np.allclose(from_matrix(state.target_pose)[:3, 3], handle[:3, 3], atol=1e-3)
    state = twin.update((robot_at(far, 0.3), 3), (seen(jumped, 0.3), 3))[0].message  # seen from afar: taken
    assert from_matrix(state.target_pose)[0, 3] == pytest.approx(jumped[0, 3], abs=1e-3)


def test_a_real_worlds_twin_lays_its_fixture_out_where_the_target_is_first_seen_in_its_episode():
    """A real cell's start event has no seed: the twin's drawer is where this episode's first sighting puts it, and
    a sighting the last episode made (of the last world) is not taken."""
    import json

    from capture.cores.convert import header
    from capture.messages import Detection, Detections, EpisodeEvent, RobotState

    plant = PlantCore(PlantConfig(task="drawer_open", obstacle=None, camera=False))
    plant.start_episode(0, 9)
    handle, grasp = plant.state.target_pose, plant.cell.task.grasp_pose()
    twin = TwinCore(TwinConfig(task="drawer_open", obstacle=None, distance_noise=0.0))

    def start(episode):
        return EpisodeEvent(header=header(episode + 1, 0.0, episode), start=True, task="drawer_open", real_world=True,
                            world_json=json.dumps({"world": "real", "task": "drawer_open"}))

    def seen(pose, episode, t):
        return Detections(header=header(1, t, episode), detections=[
            Detection(label="drawer_handle", kind="target", pose=matrix(pose), score=0.9)])

    robot = RobotState(header=header(1, 0.1, 1), joint_positions=plant.state.qpos.tolist(), gripper_width=0.05,
                       gripper_open=True)
    twin.start_episode(start(1), 1)
    elsewhere = handle.copy()
    elsewhere[:2, 3] += (-0.05, 0.2)  # the last episode's drawer, pulled open, somewhere else
    state = twin.update((robot, 1), (seen(elsewhere, 0, 0.05), 7))[0].message
    assert not state.target_seen and [i.topic.split("/", 2)[2] for i in state.header.inputs] == ["robot/state"]
    state = twin.update((robot, 2), (seen(handle, 1, 0.1), 8))[0].message
    assert state.target_seen
    assert np.allclose(from_matrix(state.grasp_pose), grasp, atol=1e-5)
    assert state.d_gp == pytest.approx(plant.state.d_gp, abs=1e-4) and not state.task_done


def test_the_twin_takes_a_button_the_fingers_hide_as_pressed_as_they_prove():
    from capture.cores.convert import header
    from capture.messages import Detection, Detections, RobotState
    from planning.kinematics import ik_tcp_nearest
    from planning.transforms import down_pose
    from twin.tasks import FINGERTIP_BELOW_TCP

    plant = PlantCore(PlantConfig(task="button_press", obstacle=None, camera=False))
    twin = TwinCore(TwinConfig(task="button_press", obstacle=None, distance_noise=0.0))
    out = plant.start_episode(0, 4)
    twin.start_episode(out[0].message, 0)
    button = plant.state.target_pose

    def robot_at(fingertip_z, t):
        tcp = down_pose(button[:3, 3] + np.array([0.0, 0.0, fingertip_z - button[2, 3] + FINGERTIP_BELOW_TCP]))
        q = ik_tcp_nearest(tcp, plant.state.qpos).q
        return RobotState(header=header(1, t, 0), joint_positions=q.tolist(), gripper_width=0.0, gripper_open=False)

    seen = Detections(header=header(1, 0.1, 0), detections=[Detection(label="button", kind="target",
                                                                       pose=matrix(button), score=0.9)])
    assert not twin.update((robot_at(button[2, 3] + 0.05, 0.1), 1), (seen, 1))[0].message.task_done
    state = twin.update((robot_at(button[2, 3] - 0.005, 0.2), 2), None)[0].message  # 5 mm: not enough
    assert not state.task_done and from_matrix(state.target_pose)[2, 3] == pytest.approx(button[2, 3] - 0.005, abs=1e-4)
    assert twin.update((robot_at(button[2, 3] - 0.009, 0.3), 3), None)[0].message.task_done


def test_a_robot_state_rests_on_the_frame_lag_frames_before_the_newest():
    from capture.cores.twin_update import RestingFrame

    lagged = RestingFrame(lag=1)
    # camera sequences the robot states name (0: no frame that period); the first frame has none before it
    assert [lagged.wanted(c) for c in (0, 5, 0, 6, 6, 0, 7)] == [0, 0, 0, 5, 5, 5, 6]
    assert [RestingFrame(lag=0).wanted(c) for c in (0, 3)] == [0, 3]
    two = RestingFrame(lag=2)
    assert [two.wanted(c) for c in (4, 5, 6)] == [0, 0, 4]


def test_a_log_from_before_the_task_zone_replays_on_the_papers_switch():
    from capture.nodes.base import SessionSettings
    from capture.nodes.configs import planner_config

    old = SessionSettings(task="pick_place", seeds=(SEED,),
                          planner={"mode": "adaptive", "d_t": 0.29, "d_s": 0.037, "policy": None})
    assert planner_config(old).planner.task_zone == 0.0
    assert planner_config(SessionSettings(seeds=(SEED,), planner={"task_zone": 0.15})).planner.task_zone == 0.15
    assert planner_config(old, task_zone=0.1).planner.task_zone == 0.1  # what-if --set task_zone=0.1


def test_a_log_from_before_the_zone_floor_replays_with_d_f_as_its_floor_and_a_new_one_with_its_own():
    from capture.nodes.base import SessionSettings
    from capture.nodes.configs import planner_config
    from twincell.spec import D_F, ZONE_FLOOR

    old = SessionSettings(seeds=(SEED,), planner={"task_zone": 0.15})
    assert planner_config(old).planner.zone_floor == D_F
    assert planner_config(old, d_f=0.12).planner.zone_floor == 0.12  # what-if --set d_f on such a log moves it too
    assert planner_config(old, zone_floor=0.1).planner.zone_floor == 0.1
    new = SessionSettings(seeds=(SEED,), planner={"task_zone": 1.5, "zone_floor": ZONE_FLOOR})
    assert planner_config(new).planner.zone_floor == ZONE_FLOOR != D_F
