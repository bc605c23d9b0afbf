"""The plant's foreign object (``--foreign KIND --foreign-steps A:B``): in the workspace from step A until
step B and far away otherwise, part of the episode's world, seen by the camera and halted on by
perception, no collision unless the arm truly hits it, and no change to the physics otherwise."""

import json

import numpy as np
import pytest

from capture.cores.perception import PerceptionCore
from capture.cores.plant import PlantConfig, PlantCore
from capture.messages import EpisodeOutcome, RobotCommand
from twin.foreign import FOREIGN_KINDS
from twincell.errors import ConfigError


def _by(outputs):
    return {o.suffix: o for o in outputs}


def test_the_session_refuses_an_unknown_foreign_kind_and_lists_the_kinds(capsys):
    from twincell.cli import main

    with pytest.raises(SystemExit):
        main(["session", "--task", "button_press", "--foreign", "teapot"])
    err = capsys.readouterr().err
    assert "unknown foreign object 'teapot'" in err and all(kind in err for kind in FOREIGN_KINDS)


def test_foreign_options_are_checked():
    with pytest.raises(ConfigError, match="kind must be one of"):
        PlantConfig(foreign="teapot", foreign_steps=(1, 2))
    with pytest.raises(ConfigError, match="A < B"):
        PlantConfig(foreign="sphere", foreign_steps=(5, 5))


def test_foreign_argument_parsing():
    from twincell.cli import build_parser, main

    args = build_parser().parse_args(["session", "--task", "button_press", "--foreign", "box", "--foreign-steps", "3:9",
                                      "--width", "320", "--height", "240", "--camera-hz", "4", "--max-steps", "50"])
    from twincell.verbs.session import session_config

    config = session_config(args)
    assert (config.foreign, config.foreign_steps, config.width, config.height, config.camera_hz, config.spec.max_steps) == \
        ("box", (3, 9), 320, 240, 4.0, 50)
    assert session_config(build_parser().parse_args(["session", "--task", "button_press", "--foreign", "sphere"])) \
        .foreign_steps == (20, 60)
    assert main(["session", "--task", "button_press", "--foreign-steps", "3:9"]) == 2  # needs --foreign
    with pytest.raises(SystemExit):
        build_parser().parse_args(["session", "--task", "button_press", "--foreign", "box", "--foreign-steps", "9:3"])


@pytest.mark.render
def test_foreign_object_is_in_the_world_and_the_camera_between_a_and_b_and_perception_halts(render_available):
    if not render_available:
        pytest.skip("no Vulkan device")
    plant = PlantCore(PlantConfig(task="button_press", width=320, height=240, camera_hz=20, max_steps=10,
                                  foreign="sphere", foreign_steps=(3, 6)))
    perception = PerceptionCore()
    perception.start_episode(0)
    out = plant.start_episode(0, 5)
    world = json.loads(out[0].message.world_json)
    assert world["foreign"]["kind"] == "sphere" and world["foreign"]["steps"] == [3, 6]
    x, y, z = world["foreign"]["position"]
    assert 0.30 <= x <= 0.50 and -0.25 <= y <= 0.25 and z == pytest.approx(0.025)
    target = np.asarray(world["target_pose"])[:2, 3]
    assert np.linalg.norm(np.array([x, y]) - target) > 0.10
    assert json.loads(plant.start_episode(1, 5)[0].message.world_json)["foreign"] == world["foreign"]  # seeded
    out = plant.start_episode(0, 5)
    pixels, halts, safety, truth = [], [], [], []
    while True:
        o = _by(out)
        fid = plant._foreign[0].per_scene_id
        pixels.append(int((plant._camera.last_raw.segmentation == fid).sum()))
        result = _by(perception.process(0, *[(o[k].message, o[k].sequence) for k in
                                              ("camera/color", "camera/depth", "camera/calibration", "tf")]))
        halts.append(result["perception/detections"].message.halt)
        safety.append(result["safety"].message.halt if "safety" in result else None)
        truth.append(o["plant/truth"].message.halt)
        if plant.done:
            break
        out = plant.step(None)
    present = [3 <= step < 6 for step in range(len(pixels))]
    assert [p > 100 for p in pixels] == present, pixels
    assert truth == present
    assert halts == [False] * 3 + [True] * 5 + [False] * 3  # cleared after 3 frames without it
    assert safety == [None] * 3 + [True] + [None] * 4 + [False] + [None] * 2


def _commands_down_onto(plant, xy, steps: int):
    """Joint targets that take the TCP from above ``xy`` down to 2 cm over the table in ``steps`` steps."""
    from planning.kinematics import ik_tcp_nearest
    from planning.transforms import down_pose

    q = plant.state.qpos
    path = []
    for z in np.linspace(0.25, 0.02, steps):
        q = ik_tcp_nearest(down_pose([xy[0], xy[1], z]), q).q
        path.append(q)
    return path


@pytest.mark.parametrize("steps, outcome", [((0, 100), EpisodeOutcome.EPISODE_OUTCOME_COLLISION),
                                            ((60, 100), EpisodeOutcome.EPISODE_OUTCOME_OVERTIME)])
def test_the_arm_driven_into_the_foreign_object_collides_only_while_it_is_there(steps, outcome):
    plant = PlantCore(PlantConfig(task="button_press", obstacle=None, camera=False, max_steps=40, foreign="box",
                                  foreign_steps=steps))
    world = json.loads(plant.start_episode(0, 5)[0].message.world_json)
    path = _commands_down_onto(plant, world["foreign"]["position"], 30)
    while not plant.done:
        q = path[min(plant.state.step, len(path) - 1)]
        plant.step(RobotCommand(for_step=plant.state.step, joint_targets=q.tolist(), gripper_open=True), 1)
    assert plant.outcome == outcome


def test_a_foreign_object_the_arm_does_not_touch_changes_no_physics():
    def run(foreign):
        plant = PlantCore(PlantConfig(task="pick_place", camera=False, max_steps=40, foreign=foreign,
                                      foreign_steps=(3, 30)))
        plant.start_episode(0, 5)
        rng = np.random.default_rng(1)
        q, states = plant.state.qpos.copy(), []
        while not plant.done:
            q = q + rng.normal(0.0, 0.02, 6)
            plant.step(RobotCommand(for_step=plant.state.step, joint_targets=q.tolist(), gripper_open=True), 1)
            states.append(np.concatenate([plant.state.qpos, plant.state.target_pose.ravel()]))
        return np.array(states), plant.outcome

    (plain, plain_outcome), (with_box, box_outcome) = run(None), run("box")
    assert np.array_equal(plain, with_box)
    assert plain_outcome == box_outcome
