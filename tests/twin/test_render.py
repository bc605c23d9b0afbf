"""RGB-D rendering on the CPU: colour, metric depth, segmentation and intrinsics agree with the scene."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from twin.cell import Cell, CellConfig

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def frame_and_state():
    cell = Cell(CellConfig(task="pick_place", obstacle="plate", render=True, width=320, height=240))
    state = cell.reset(1)
    return cell.render(), state, cell


def test_frame_shapes_and_types(frame_and_state):
    frame, _, _ = frame_and_state
    assert frame.color.shape == (240, 320, 3) and frame.color.dtype == np.uint8
    assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.float32
    assert frame.segmentation.shape == (240, 320)
    assert frame.intrinsics.shape == (3, 3) and frame.intrinsics[2, 2] == 1


def test_depth_at_the_target_is_its_distance_along_the_optical_axis(frame_and_state):
    frame, state, _ = frame_and_state
    target_name = "cube" if "cube" in [frame.labels.get(i) for i in np.unique(frame.segmentation)] else "bicylinder"
    ids = [i for i, n in frame.labels.items() if n == target_name]
    mask = np.isin(frame.segmentation, ids)
    assert mask.sum() > 10
    # Back-project the target's pixels and compare their centroid with the true position.
    v, u = np.nonzero(mask)
    z = frame.depth[v, u]
    k = frame.intrinsics
    pts = np.stack([(u + 0.5 - k[0, 2]) * z / k[0, 0], (v + 0.5 - k[1, 2]) * z / k[1, 1], z], axis=1)
    world = pts @ frame.camera_pose[:3, :3].T + frame.camera_pose[:3, 3]
    centre = state.target_pose[:3, 3]
    assert np.linalg.norm(world.mean(axis=0)[:2] - centre[:2]) < 0.02
    assert np.all(np.abs(world[:, 2]) < 0.06)  # every pixel lies on the small object, not behind it


def test_obstacle_is_segmented(frame_and_state):
    frame, _, _ = frame_and_state
    names = {frame.labels.get(int(i)) for i in np.unique(frame.segmentation)}
    assert {"obstacle", "table"} <= names


def test_the_cells_shaders_give_the_pictures_of_sapiens_default_ones(frame_and_state):
    """twin/shaders/fast is SAPIEN's forward pipeline made to give what the deferred default gives; a
    second camera with the default shaders at the same place must see the same frame."""
    import sapien

    _, _, cell = frame_and_state
    default = sapien.render.RenderCameraComponent(cell.camera.width, cell.camera.height)
    default.set_fovy(cell.camera.fovy, compute_x=True)
    default.near, default.far = cell.camera.near, cell.camera.far
    mount = sapien.Entity()
    mount.add_component(default)
    cell.scene.add_entity(mount)
    mount.set_pose(cell.camera.entity.pose)
    cell.scene.update_render()
    pictures = {}
    for cam in (cell.camera, default):
        cam.take_picture()
        pictures[cam is default] = [cam.get_picture(n) for n in ("Color", "Position", "Segmentation")]
    (fast_c, fast_p, fast_s), (ref_c, ref_p, ref_s) = pictures[False], pictures[True]
    cell.scene.remove_entity(mount)
    np.testing.assert_array_equal(fast_s[..., 1], ref_s[..., 1])
    np.testing.assert_array_equal(fast_p[..., 3] < 1, ref_p[..., 3] < 1)
    hit = ref_p[..., 3] < 1
    assert np.abs(fast_p[..., :3] - ref_p[..., :3])[hit].max() < 1e-5
    grey = np.abs(fast_c[..., :3] - ref_c[..., :3]).max(axis=-1) * 255
    assert (grey > 0.5).mean() < 1e-3  # at most a few silhouette pixels differ
    assert np.median(ref_c[..., :3]) > 0.1  # and the frame is not black


def test_physics_only_needs_no_vulkan_and_rendering_says_what_to_install():
    code = (
        "from twin.cell import Cell, CellConfig\n"
        "from twincell.errors import RenderingUnavailable\n"
        "c = Cell(CellConfig()); s = c.reset(0); s = c.step(s.qpos, True); print('physics ok')\n"
        "try:\n    Cell(CellConfig(render=True))\n"
        "except RenderingUnavailable as e:\n    print('render error:', e)\n"
    )
    env = dict(os.environ, VK_ICD_FILENAMES="/nonexistent_icd.json")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert "physics ok" in proc.stdout, proc.stderr
    assert "render error:" in proc.stdout and "mesa-vulkan-drivers" in proc.stdout, proc.stdout + proc.stderr
