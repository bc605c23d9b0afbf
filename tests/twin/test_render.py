"""RGB-D rendering on the CPU: colour, metric depth, segmentation and intrinsics agree with the scene."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from twin import Cell, CellConfig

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


def test_physics_only_needs_no_vulkan_and_rendering_says_what_to_install():
    code = (
        "from twin import Cell, CellConfig\n"
        "from twincell.errors import RenderingUnavailable\n"
        "c = Cell(CellConfig()); s = c.reset(0); s = c.step(s.qpos, True); print('physics ok')\n"
        "try:\n    Cell(CellConfig(render=True))\n"
        "except RenderingUnavailable as e:\n    print('render error:', e)\n"
    )
    env = dict(os.environ, VK_ICD_FILENAMES="/nonexistent_icd.json")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert "physics ok" in proc.stdout, proc.stderr
    assert "render error:" in proc.stdout and "mesa-vulkan-drivers" in proc.stdout, proc.stdout + proc.stderr
