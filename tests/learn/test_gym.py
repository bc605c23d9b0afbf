"""Gymnasium's conventions: the ids register on ``import twincell``, every environment passes
``check_env`` without a warning, and ``render_mode="rgb_array"`` gives the twin camera's frame."""

from __future__ import annotations

import gc
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from learn.registration import ENV_IDS
from twin.tasks import TASKS
from twincell.errors import UnknownNameError

ROOT = Path(__file__).resolve().parents[2]
IDS = sorted(ENV_IDS.values())


def test_importing_twincell_registers_every_task_without_loading_the_twin():
    code = (
        "import sys, twincell, gymnasium as gym\n"
        f"ids = {IDS!r}\n"
        "print(all(i in gym.registry for i in ids), 'sapien' in sys.modules, 'torch' in sys.modules,"
        " 'learn.envs' in sys.modules)\n"
        "print(*[gym.make(i).unwrapped.config.task for i in ids])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    registered, made = out.splitlines()
    assert registered.split() == ["True", "False", "False", "False"]
    assert made.split() == [task for _, task in sorted((ENV_IDS[t], t) for t in ENV_IDS)]
    assert set(ENV_IDS) == set(TASKS)


def test_an_id_takes_the_usual_overrides_and_keeps_its_task():
    env = gym.make(ENV_IDS["drawer_open"], d_t=0.2, motion="2d")
    config = env.unwrapped.config
    assert (config.task, config.planner.d_t, config.spec.motion) == ("drawer_open", 0.2, "2d")


def _check_without_warnings(env: gym.Env, **options) -> None:
    gc.collect()  # what earlier tests left for the collector (an unclosed file's ResourceWarning) is not this env's
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, **options)
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", IDS)
def test_every_environment_passes_gymnasiums_checker(env_id):
    """Spaces, reset's seeding and determinism, step's returns; the render mode is checked below, where
    a Vulkan device is there."""
    _check_without_warnings(gym.make(env_id).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_the_same_seed_gives_the_same_episode_and_another_seed_another(env_id):
    env = gym.make(env_id).unwrapped
    first, info = env.reset(seed=11)
    again, info_again = env.reset(seed=11)
    other, info_other = env.reset(seed=12)
    assert np.array_equal(first, again) and info["cell_seed"] == info_again["cell_seed"]
    assert info_other["cell_seed"] != info["cell_seed"] and not np.array_equal(first, other)
    assert env.observation_space.contains(first) and first.dtype == np.float32


def test_the_render_modes_are_declared_and_an_unknown_one_is_refused():
    from learn.envs import TwinCellEnv

    env = gym.make(ENV_IDS["cube_push"])
    assert env.metadata["render_modes"] == ["rgb_array"] and env.metadata["render_fps"] == 20
    env.reset(seed=0)
    assert env.unwrapped.render() is None  # no render mode: nothing is rendered
    with pytest.raises(UnknownNameError, match="render mode 'ansi'.*rgb_array"):
        TwinCellEnv(render_mode="ansi")  # (gym.make turns "human" into a window over rgb_array)


@pytest.mark.render
@pytest.mark.parametrize("env_id", IDS)
def test_every_environment_passes_gymnasiums_checker_with_its_render_mode(env_id):
    _check_without_warnings(gym.make(env_id, render_mode="rgb_array").unwrapped)


@pytest.mark.render
def test_rgb_array_is_the_twin_cameras_colour_frame_and_rendering_leaves_the_episode_alone():
    plain = gym.make(ENV_IDS["pick_place"])
    seen = gym.make(ENV_IDS["pick_place"], render_mode="rgb_array")
    obs, _ = plain.reset(seed=4)
    obs_seen, _ = seen.reset(seed=4)
    assert np.array_equal(obs, obs_seen)
    first = seen.render()
    assert first.shape == (480, 640, 3) and first.dtype == np.uint8 and first.std() > 10
    assert np.array_equal(first, seen.unwrapped.cell.render().color)  # the camera's own frame
    for k in range(4):
        action = np.full(7, 0.5 * (-1) ** k, np.float32)
        a, b = plain.step(action), seen.step(action)
        assert np.array_equal(a[0], b[0]) and a[1:4] == b[1:4]
    assert np.abs(seen.render().astype(int) - first).max() > 0  # the obstacle and the arm have moved
