"""Perception: camera sources and their conversions, the noise model, bad input, and accuracy against the
twin's ground truth on rendered, noisy, moving scenes (the `render` tests need lavapipe or a GPU)."""

from __future__ import annotations

import argparse
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from capture.perception import (CameraFrame, DepthNoise, PerceptionConfig, apply_depth_noise, perceive,
                                perceive_stages, realsense_to_frame)
from capture.perception.evaluate import EvalConfig, evaluate, orientation_error_deg
from capture.perception.models import MODELS, rot_z
from twincell.errors import ConfigError

K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])


# -- camera sources ------------------------------------------------------------------------------
def test_realsense_conversion_scales_depth_and_orders_colour():
    z16 = np.array([[0, 1000], [2500, 65535]], dtype=np.uint16)
    bgr = np.zeros((2, 2, 3), np.uint8)
    bgr[..., 0] = 200  # blue in BGR order
    bgr[..., 2] = 10
    intr = {"fx": 615.2, "fy": 614.8, "ppx": 321.1, "ppy": 238.9}
    f = realsense_to_frame(z16, 0.001, bgr, "bgr8", intr, time=1.5, seq=3)
    assert f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth, [[0.0, 1.0], [2.5, 65.535]], rtol=1e-6)
    assert f.depth[0, 0] == 0.0  # no return stays no return
    assert (f.color[..., 2] == 200).all() and (f.color[..., 0] == 10).all()  # now RGB
    np.testing.assert_allclose(f.intrinsics, [[615.2, 0, 321.1], [0, 614.8, 238.9], [0, 0, 1]])
    assert f.time == 1.5 and f.seq == 3
    rgb = realsense_to_frame(z16, 0.00025, bgr, "rgb8", SimpleNamespace(**intr))  # an rs.intrinsics look-alike
    assert (rgb.color == bgr).all() and rgb.depth[0, 1] == pytest.approx(0.25)
    assert rgb.intrinsics[0, 2] == pytest.approx(321.1)


@pytest.mark.parametrize("bad", [
    dict(depth_z16=np.zeros((2, 2), np.float32)),
    dict(depth_scale=0.0),
    dict(color=np.zeros((2, 2), np.uint8)),
    dict(color_format="yuyv"),
    dict(intrinsics={"fx": 1.0}),
    dict(intrinsics={"fx": -1.0, "fy": 1, "ppx": 0, "ppy": 0}),
])
def test_realsense_conversion_rejects_bad_buffers(bad):
    args = dict(depth_z16=np.zeros((2, 2), np.uint16), depth_scale=0.001, color=np.zeros((2, 2, 3), np.uint8),
                color_format="rgb8", intrinsics={"fx": 1, "fy": 1, "ppx": 0, "ppy": 0}) | bad
    with pytest.raises(ConfigError):
        realsense_to_frame(**args)


def test_depth_noise_is_seeded_and_depth_proportional():
    depth = np.full((200, 200), 0.5, np.float32)
    depth[:, 100:] = 1.2
    depth[:5, :5] = 0.0
    color = np.full((200, 200, 3), 128, np.uint8)
    noise = DepthNoise(dropout=0.05, edge_dropout=1.0)
    c1, d1 = apply_depth_noise(color, depth, noise, np.random.default_rng(4))
    c2, d2 = apply_depth_noise(color, depth, noise, np.random.default_rng(4))
    assert np.array_equal(d1, d2) and np.array_equal(c1, c2)
    assert (d1[:5, :5] == 0).all()
    near, far = d1[10:, 10:95], d1[:, 105:]
    for patch, z in ((near, 0.5), (far, 1.2)):
        kept = patch[patch > 0]
        assert abs(kept.mean() - z) < 0.001
        assert kept.std() == pytest.approx(0.001 + 0.002 * z * z, rel=0.1)
        assert 0.03 < (patch == 0).mean() < 0.07
    assert (d1[:, 99:101] == 0).all()  # the depth edge drops out
    with pytest.raises(ConfigError):
        DepthNoise(dropout=1.5)


# -- bad input ---------------------------------------------------------------------------------------
def _frame(depth, color=None, k=K):
    h, w = depth.shape[:2] if depth.ndim >= 2 else (480, 640)
    color = np.zeros((h, w, 3), np.uint8) if color is None else color
    return CameraFrame(color=color, depth=depth, intrinsics=k, camera_pose=np.eye(4))


@pytest.mark.parametrize("frame, words", [
    (_frame(np.zeros((480, 640), np.float32)), "no valid"),
    (_frame(np.full((480, 640), np.nan, np.float32)), "no valid"),
    (_frame(np.ones((240, 320), np.float32)), "expected 640x480"),
    (_frame(np.ones((480, 640), np.float32), np.zeros((240, 320, 3), np.uint8)), "do not match"),
    (_frame(np.ones((480, 640), np.float32), np.zeros((480, 640, 3), np.float32)), "uint8"),
    (_frame(np.ones((480, 640), np.uint16)), "float"),
    (_frame(np.ones((480, 640), np.float32), k=np.zeros((3, 3))), "intrinsics"),
    (CameraFrame(color=None, depth=None, intrinsics=K), "no colour or depth"),
])
def test_bad_frames_give_a_reason_not_an_exception(frame, words):
    result = perceive(frame, PerceptionConfig())
    assert result.detections == [] and result.unknown == []
    assert result.reason is not None and words in result.reason


def test_garbage_frames_never_raise():
    rng = np.random.default_rng(0)
    pose = np.eye(4)
    pose[:3, 3] = (0.8, -0.5, 0.5)
    for _ in range(2):
        depth = rng.uniform(0.2, 1.5, (480, 640)).astype(np.float32)
        depth[rng.random(depth.shape) < 0.3] = np.nan
        depth[rng.random(depth.shape) < 0.02] = np.inf
        depth[rng.random(depth.shape) < 0.02] = -1.0
        color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        result = perceive(CameraFrame(color, depth, K, pose), PerceptionConfig())
        assert result.detections == []


def test_config_is_validated():
    with pytest.raises(ConfigError, match="unknown object"):
        PerceptionConfig(objects=("cube", "teapot"))
    with pytest.raises(ConfigError):
        PerceptionConfig(min_score=1.5)
    with pytest.raises(ConfigError):
        PerceptionConfig(fixture_min_score=0.0)
    with pytest.raises(ConfigError):
        PerceptionConfig(voxel=-0.001)
    with pytest.raises(ConfigError):
        PerceptionConfig(workspace=(1, 0, 0, 1, 1))
    with pytest.raises(ConfigError):
        EvalConfig(frames=0)


def test_orientation_error_respects_symmetry():
    r = rot_z(math.radians(90 + 7))
    assert orientation_error_deg(r, np.eye(3), 4) == pytest.approx(7, abs=1e-6)
    assert orientation_error_deg(r, np.eye(3), 2) == pytest.approx(83, abs=1e-6)
    assert orientation_error_deg(r, np.eye(3), 1) == pytest.approx(97, abs=1e-6)
    assert orientation_error_deg(r, np.eye(3), 0) == pytest.approx(0, abs=1e-6)


def test_models_follow_the_twin():
    from twin.obstacle import OBSTACLE_SHAPES
    from twin.tasks import CUBE_HALF

    assert MODELS["cube"].parts[0].size == (CUBE_HALF,) * 3
    for name, size in OBSTACLE_SHAPES.items():
        assert np.allclose(np.asarray(MODELS[name].parts[0].size) * 2, size)
    assert {"cube", "bicylinder", "drawer_handle", "switch_lever", "button", "push_cube"} <= set(MODELS)


# -- registration ----------------------------------------------------------------------------------
def _theta(model, x=0.40, y=0.02, yaw=0.3, joint=0.0):
    th = np.array(model.defaults, float)
    th[0], th[1] = x, y
    if "yaw" in model.free:
        th[3] = yaw
    if "joint" in model.free:
        th[4] = joint
    return th


EYE = np.array([0.80, -0.50, 0.50])  # the cell's camera


def _visible_points(model, theta, rng, sigma=0.0, n=600):
    """Points where the camera's rays first meet the model (a synthetic depth view), with Gaussian noise
    of ``sigma`` along each ray, as a D435i's depth noise."""
    from capture.perception.sdf import _body_pose, model_raycast

    aim = model.samples @ _body_pose(model, theta)[:3, :3].T + theta[:3]
    aim = aim[rng.choice(len(aim), n)] + rng.normal(0, 0.004, (n, 3))
    dirs = aim - EYE
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t, _ = model_raycast(model, EYE, dirs, theta[None])
    hit = np.isfinite(t[0])
    t = t[0][hit] + rng.normal(0, sigma, hit.sum())
    return EYE + t[:, None] * dirs[hit]


def test_sdf_jacobian_matches_finite_differences():
    from capture.perception.sdf import model_sdf, model_sdf_jac

    rng = np.random.default_rng(0)
    for model in MODELS.values():
        theta = np.repeat(_theta(model)[None], 3, axis=0)
        theta[:, 3] += rng.uniform(-1, 1, 3)
        theta[:, 4] = rng.uniform(-0.5, 0.5, 3) if "joint" in model.free else 0.0
        reach = float(np.abs(model.samples).max())
        pts = theta[0, :3] + rng.uniform(-1.5 * reach, 1.5 * reach, (200, 3))
        sd, jac = model_sdf_jac(model, pts, theta)
        np.testing.assert_allclose(sd, model_sdf(model, pts, theta), atol=1e-12)
        for i in range(5):
            bumped = theta.copy()
            bumped[:, i] += 1e-7
            numeric = (model_sdf(model, pts, bumped) - sd) / 1e-7
            assert (np.abs(numeric - jac[..., i]) < 1e-4).mean() > 0.99, (model.label, i)


def test_raycast_lands_on_the_model_surface():
    from capture.perception.sdf import model_raycast, model_sdf

    rng = np.random.default_rng(1)
    for model in MODELS.values():
        theta = _theta(model, joint=0.3)
        pts = _visible_points(model, theta, rng)
        assert len(pts) > 300, model.label
        assert np.abs(model_sdf(model, pts, theta[None])[0]).max() < 1e-9
        t, _ = model_raycast(model, EYE, np.array([[0.0, 0.0, 1.0]]), theta[None])  # straight up: a miss
        assert np.isinf(t).all()


def test_open3d_icp_recovers_a_displaced_pose():
    from capture.perception.clouds import point_cloud
    from capture.perception.refine import icp_refine

    rng = np.random.default_rng(2)
    for label in ("cube", "bicylinder", "drawer_handle", "switch_lever"):
        model = MODELS[label]
        truth = _theta(model, joint=0.35)
        cloud = point_cloud(_visible_points(model, truth, rng, sigma=0.0005, n=400))
        start = truth.copy()
        start[:2] += (0.002, -0.0015)
        start[3] += math.radians(4)
        start[4] += 0.05 if "joint" in model.free else 0.0
        got = icp_refine(model, cloud, start)
        assert np.linalg.norm(got[:2] - truth[:2]) < 0.0006, label
        assert abs(got[3] - truth[3]) < math.radians(1.0), label
        assert abs(got[4] - truth[4]) < 0.02, label
        assert got[2] == truth[2]  # a fixed parameter stays fixed


def test_open3d_icp_gives_the_same_bytes_every_call():
    # Open3D sums ICP's normal equations in a TBB parallel_reduce: on two threads its split, and so the
    # last bits of the pose, changed from call to call (4 distinct results in 60 repeats here) until perception
    # limited Open3D to one thread.
    from capture.perception.clouds import open3d, point_cloud
    from capture.perception.refine import icp_refine

    rng = np.random.default_rng(4)
    model = MODELS["bicylinder"]
    truth = _theta(model)
    cloud = point_cloud(_visible_points(model, truth, rng, sigma=0.0005, n=1500))
    start = truth.copy()
    start[:2] += (0.002, -0.0015)
    start[3] += math.radians(4)
    results = {icp_refine(model, cloud, start).tobytes() for _ in range(100)}
    assert open3d().utility.get_max_threads() == 1
    assert len(results) == 1


def test_projective_refinement_has_no_noise_bias():
    """Depth noise runs along the camera rays; fitting each point along its own ray keeps the bicylinder's
    yaw unbiased where nearest-surface residuals pull it toward the far side."""
    from capture.perception.refine import refine_projective

    model = MODELS["bicylinder"]
    errors = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        truth = _theta(model, yaw=rng.uniform(-1.5, 1.5))
        pts = _visible_points(model, truth, rng, sigma=0.0018, n=700)
        start = truth.copy()
        start[:2] += rng.normal(0, 0.001, 2)
        start[3] += math.radians(3)
        got = refine_projective(model, pts, EYE, start[None], 6)[0]
        errors.append(math.degrees((got[3] - truth[3] + math.pi / 2) % math.pi - math.pi / 2))
        assert np.linalg.norm(got[:2] - truth[:2]) < 0.001
    assert abs(np.mean(errors)) < 0.6 and np.median(np.abs(errors)) < 1.2, errors


def test_least_unseen_plate_wins_a_near_tie():
    from capture.perception.fitting import _prefer_compact_plate

    scores = {"plate": 0.80, "plate-large": 0.83, "bar": 0.50}
    _prefer_compact_plate(scores, {"plate": 0.07, "plate-large": 0.17, "bar": 0.2})
    assert max(scores, key=scores.get) == "plate" and scores["plate"] == 0.80
    scores = {"plate": 0.55, "plate-large": 0.83}  # a plate cannot explain a large plate's view
    _prefer_compact_plate(scores, {"plate": 0.0, "plate-large": 0.02})
    assert max(scores, key=scores.get) == "plate-large"


# -- rendered scenes ---------------------------------------------------------------------------
def _assert_targets(report):
    assert report["label_accuracy"] >= 0.99, report["objects"]
    assert report["position_error_mm"]["median"] <= 2.0, report["objects"]
    assert report["position_error_mm"]["p95"] <= 5.0, report["objects"]
    assert report["orientation_error_deg"]["median"] <= 2.0, report["objects"]


@pytest.mark.render
@pytest.mark.parametrize("task, obstacle, motion, seed", [
    ("pick_place", "plate", "1d", 0), ("drawer_open", "bar", "2d", 11), ("light_switch", "plate", "3d", 11),
    ("button_press", "plate-large", "1d", 11), ("cube_push", "plate", "2d", 11),
    ("pick_place", "plate", "3d", 1005),  # the plate passes under the gripper, partly hidden by the arm
])
def test_every_task_meets_the_targets_on_noisy_moving_frames(task, obstacle, motion, seed):
    report = evaluate(EvalConfig(task=task, obstacle=obstacle, motion=motion, frames=8, frames_per_seed=4, seed=seed,
                                 steps_between=4))
    target = {"pick_place": "cube", "drawer_open": "drawer_handle", "light_switch": "switch_lever",
              "button_press": "button", "cube_push": "push_cube"}[task]
    assert report["objects"].get(target, {}).get("scored", 0) >= 1 or task == "pick_place"
    _assert_targets(report)
    assert report["spurious_unknown"] == 0  # no unknown-object halt on a cell that holds none
    if task == "pick_place":  # both the cube and the bicylinder are in the cell and told apart
        assert {"cube", "bicylinder"} <= set(report["objects"])
        assert all(report["objects"][k]["label_accuracy"] == 1.0 for k in ("cube", "bicylinder"))


@pytest.mark.render
@pytest.mark.parametrize("task, kind", [
    ("cube_push", "box"), ("light_switch", "sphere"),  # colours no model has
    ("cube_push", "red-sphere"), ("drawer_open", "red-box"),  # the cube's colour, other shapes
])
def test_foreign_object_is_unknown_never_a_known_label(task, kind):
    report = evaluate(EvalConfig(task=task, motion="2d", frames=6, frames_per_seed=3, seed=5, foreign=kind))
    assert report["foreign_frames"] >= 4
    assert report["unknown_recall"] == 1.0
    assert report["foreign_mislabelled"] == 0
    assert report["label_accuracy"] >= 0.99


@pytest.mark.render
def test_target_half_hidden_by_the_obstacle_is_still_found_and_the_obstacle_comes_first():
    import sapien

    from capture.perception.camera import SapienCameraSource
    from capture.perception.evaluate import robot_boxes
    from twin.cell import CAMERA_EYE, Cell, CellConfig

    cell = Cell(CellConfig(task="pick_place", obstacle="plate", render=True))
    state = cell.reset(2)
    target = state.target_pose[:3, 3]
    eye = np.asarray(CAMERA_EYE)
    # Put the plate on the camera's line of sight to the cube, shifted so that it hides part of it.
    s = (0.18 - eye[2]) / (target[2] - eye[2])
    on_line = eye + s * (target - eye)
    cell.obstacle.set_pose(sapien.Pose(on_line + np.array([0.0, -0.045, 0.0])))
    source = SapienCameraSource(cell, DepthNoise(), seed=1)
    frame = source.read()
    seg = source.last_raw.segmentation
    cube_id = cell.task.target_entity.per_scene_id
    seen = int((seg == cube_id).sum())
    depth = frame.depth.copy()
    result = perceive(frame, PerceptionConfig(), exclude_boxes=robot_boxes(cell))
    again = perceive(frame, PerceptionConfig(), exclude_boxes=robot_boxes(cell))
    assert np.array_equal(frame.depth, depth)  # the frame is not modified
    assert [(d.label, d.pose.tobytes(), d.score) for d in result.detections] == \
        [(d.label, d.pose.tobytes(), d.score) for d in again.detections]  # a pure function: the same bytes
    det = result.by_label(cell.task.target_label)
    assert 30 < seen, "the cube must be partly visible for this test"
    assert det is not None, result
    assert np.linalg.norm(det.pose[:3, 3] - target) < 0.005
    assert result.by_label("plate") is not None
    assert not result.unknown
    # In two stages: the obstacle alone first (nothing else, no unknown objects), the same as the whole's.
    obstacle, whole = perceive_stages(frame, PerceptionConfig(), exclude_boxes=robot_boxes(cell))
    assert [d.label for d in obstacle.detections] == ["plate"] and not obstacle.unknown
    assert obstacle.detections[0].pose.tobytes() == result.by_label("plate").pose.tobytes()
    assert [(d.label, d.pose.tobytes()) for d in whole.detections] == [(d.label, d.pose.tobytes()) for d in result.detections]
    bad = CameraFrame(frame.color[:, :-1], frame.depth, frame.intrinsics, frame.camera_pose)
    assert [r.reason for r in perceive_stages(bad)] == [perceive(bad).reason] * 2 and "match" in perceive(bad).reason


@pytest.mark.render
def test_the_obstacle_is_tracked_on_a_window_around_its_last_fit_and_found_afresh_where_it_is_not(monkeypatch):
    import sapien

    import capture.perception.core as core
    import capture.perception.tracking as tracking
    from capture.perception.camera import SapienCameraSource
    from capture.perception.evaluate import robot_boxes
    from twin.cell import Cell, CellConfig

    cell = Cell(CellConfig(task="pick_place", obstacle="plate", render=True))
    cell.reset(4)
    source = SapienCameraSource(cell, DepthNoise(), seed=3)
    last = perceive(source.read(), PerceptionConfig(), exclude_boxes=robot_boxes(cell)).by_label("plate")
    p = np.asarray(cell.obstacle.pose.p, float)
    cell.obstacle.set_pose(sapien.Pose(p + [0.006, -0.004, 0.0]))  # where it is a frame later, or about
    frame, boxes = source.read(), robot_boxes(cell)
    windows = []
    masks = core._masks

    def spy(*a):
        windows.append(a[3] if len(a) > 3 else None)
        return masks(*a)

    monkeypatch.setattr(tracking, "_masks", spy)  # the tracked obstacle's window
    monkeypatch.setattr(core, "_masks", spy)  # the whole frame
    tracked, whole = perceive_stages(frame, PerceptionConfig(), boxes, {"plate": last.params})
    (u0, v0, u1, v1), full = windows
    assert full is None and (u1 - u0) * (v1 - v0) < 0.25 * 640 * 480  # a window first, then the whole frame
    assert [d.label for d in tracked.detections] == ["plate"] and not tracked.unknown
    assert np.linalg.norm(tracked.detections[0].pose[:3, 3] - (p + [0.006, -0.004, 0.0])) < 0.004
    assert np.allclose(tracked.detections[0].pose, whole.by_label("plate").pose, atol=1e-3)
    # The whole frame's result does not rest on the obstacle's prior: it is perceive's, byte for byte.
    alone = perceive(frame, PerceptionConfig(), boxes)
    assert [(d.label, d.pose.tobytes()) for d in whole.detections] == [(d.label, d.pose.tobytes()) for d in alone.detections]
    # A prior where the plate is not (15 cm off): the window shows no plate there, the whole frame finds it.
    windows.clear()
    off = last.params + np.array([0.0, 0.15, 0.0, 0.0, 0.0])
    first, _ = perceive_stages(frame, PerceptionConfig(), boxes, {"plate": off})
    assert len(windows) == 2 and windows[0] is not None and windows[1] is None
    assert first.detections[0].pose.tobytes() == alone.by_label("plate").pose.tobytes()


@pytest.mark.render
def test_a_plate_cut_by_the_image_border_at_a_slant_is_still_the_plate():
    """Near the cell's far corner the plate leaves the image; its outline's bounding rectangle is then
    not the plate's, and the plate was an unknown object (a halt) and no obstacle (a blind twin)."""
    import sapien

    from capture.perception.camera import SapienCameraSource
    from capture.perception.evaluate import robot_boxes
    from twin.cell import Cell, CellConfig

    cell = Cell(CellConfig(task="cube_push", obstacle="plate", motion="2d", render=True))
    state = cell.reset(1073741824)
    where = np.array([0.52, -0.38, 0.18])
    cell.obstacle.set_pose(sapien.Pose(where))
    cell.step(state.qpos, True)
    cell.obstacle.set_pose(sapien.Pose(where))
    source = SapienCameraSource(cell, DepthNoise(), seed=0)
    frame = source.read()
    seg = source.last_raw.segmentation == cell.obstacle.per_scene_id
    assert seg[-1].any() or seg[:, 0].any(), "the plate must leave the image for this test"
    result = perceive(frame, PerceptionConfig(), exclude_boxes=robot_boxes(cell))
    plate = result.by_label("plate")
    assert plate is not None and not result.unknown, result
    assert np.linalg.norm(plate.pose[:2, 3] - where[:2]) < 0.005


@pytest.mark.render
@pytest.mark.parametrize("opening", [0.0, 0.03, 0.12])
def test_a_drawer_pulled_out_is_its_panel_not_an_unknown_object(opening):
    """Pulled out 2 cm or more, the drawer's panel is a mask apart from its cabinet's; as an unknown
    object it halted the arm in the middle of every pull of a session."""
    from capture.perception.camera import SapienCameraSource
    from capture.perception.evaluate import robot_boxes
    from twin.build import pose_matrix
    from twin.cell import Cell, CellConfig

    cell = Cell(CellConfig(task="drawer_open", obstacle="plate", render=True))
    state = cell.reset(1073741824)
    cell.task.art.set_qpos(np.array([-opening]))
    cell.step(state.qpos, True)
    result = perceive(SapienCameraSource(cell, DepthNoise(), seed=1).read(), PerceptionConfig(),
                      exclude_boxes=robot_boxes(cell))
    assert not result.unknown, result.unknown
    assert result.by_label("drawer_handle") is not None and result.by_label("drawer_base") is not None
    panel = result.by_label("drawer_panel")
    if opening >= 0.02:
        true_panel = pose_matrix(cell.task.drawer_link.entity.pose) @ np.array([-0.105, 0.0, 0.04, 1.0])
        assert panel is not None and np.linalg.norm(panel.pose[:2, 3] - true_panel[:2]) < 0.01


@pytest.mark.render
def test_tracked_frames_meet_the_targets_and_a_wrong_prior_is_not_believed():
    from capture.perception.camera import SapienCameraSource
    from capture.perception.evaluate import robot_boxes
    from twin.cell import Cell, CellConfig

    report = evaluate(EvalConfig(task="pick_place", motion="2d", frames=8, frames_per_seed=8, seed=3, steps_between=2,
                                 track=4))
    _assert_targets(report)
    assert report["track"] == 4 and report["spurious_unknown"] == 0
    cell = Cell(CellConfig(task="pick_place", obstacle="plate", render=True))
    state = cell.reset(4)
    frame = SapienCameraSource(cell, DepthNoise(), seed=2).read()
    boxes = robot_boxes(cell)
    alone = perceive(frame, PerceptionConfig(), exclude_boxes=boxes)
    target = alone.by_label(cell.task.target_label)
    assert np.linalg.norm(target.pose[:3, 3] - state.target_pose[:3, 3]) < 0.003
    tracked = perceive(frame, PerceptionConfig(), exclude_boxes=boxes, prior=alone.fits())
    assert np.linalg.norm(tracked.by_label(target.label).pose[:3, 3] - target.pose[:3, 3]) < 0.001
    # A prior 2.5 cm and 0.7 rad off (over the mask, but far from the object's pose): not the result.
    wrong = target.params.copy()
    wrong[:2] += 0.025 / np.sqrt(2)
    wrong[3] += 0.7
    misled = perceive(frame, PerceptionConfig(), exclude_boxes=boxes, prior={target.label: wrong})
    found = misled.by_label(target.label)
    assert found is not None and np.linalg.norm(found.pose[:3, 3] - state.target_pose[:3, 3]) < 0.003
    assert orientation_error_deg(found.pose[:3, :3], state.target_pose[:3, :3], MODELS[target.label].symmetry) < 2.0
    assert [d.label for d in misled.detections] == [d.label for d in alone.detections] and not misled.unknown


@pytest.mark.render
def test_perceive_verb_prints_the_json_report(capsys):
    from twincell.verbs import perceive as verb

    parser = argparse.ArgumentParser()  # the verb wired as twincell.cli.build_parser wires each one
    verb.add_parser(parser.add_subparsers(dest="verb")).set_defaults(func=verb.run)
    args = parser.parse_args(["perceive", "--task", "cube_push", "--frames", "2", "--seed", "3", "--foreign", "box", "--json"])
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"position_error_mm", "orientation_error_deg", "label_accuracy", "fps"}
    assert out["label_accuracy"] == 1.0 and out["position_error_mm"]["median"] < 2.0
    with pytest.raises(SystemExit):
        parser.parse_args(["perceive", "--task", "cube_push", "--frames", "0"])
