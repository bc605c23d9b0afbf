"""Prioritized replay ("Improved SAC"): the sum tree samples in proportion to priority, new transitions get the
highest priority, the importance weights correct the bias, and a short SAC training with it runs, is
deterministic, and saves a squashed policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from learn.prioritized import PrioritizedReplayBuffer, SumTree


def test_the_sum_tree_finds_each_slot_in_proportion_to_its_priority():
    tree = SumTree(5)
    assert tree.capacity == 8
    tree.set(np.arange(5), np.array([1.0, 0.0, 3.0, 2.0, 4.0]))
    assert tree.total == 10.0
    assert list(tree.find(np.array([0.0, 0.99, 1.0, 3.99, 4.0, 5.99, 6.0, 9.99]))) == [0, 0, 2, 2, 3, 3, 4, 4]
    tree.set(np.array([2, 2]), np.array([0.5, 0.5]))  # a slot sampled twice in a batch
    assert tree.total == 7.5 and tree.get(np.array([2]))[0] == 0.5
    draws = tree.find(np.random.default_rng(0).random(20000) * tree.total)
    counts = np.bincount(draws, minlength=5) / 20000
    np.testing.assert_allclose(counts, [1 / 7.5, 0, 0.5 / 7.5, 2 / 7.5, 4 / 7.5], atol=0.01)


def _buffer(n_envs=2, size=50, seed=0):
    return PrioritizedReplayBuffer(size, spaces.Box(-1, 1, (3,), np.float32), spaces.Box(-1, 1, (2,), np.float32),
                                   device="cpu", n_envs=n_envs, seed=seed)


def _fill(buffer, n):
    for k in range(n):
        obs = np.full((buffer.n_envs, 3), k, np.float32)
        buffer.add(obs, obs + 1, np.zeros((buffer.n_envs, 2), np.float32), np.full(buffer.n_envs, float(k)),
                   np.zeros(buffer.n_envs), [{} for _ in range(buffer.n_envs)])


def test_priorities_steer_the_sampling_and_the_weights_undo_the_bias():
    buffer = _buffer()
    _fill(buffer, 10)
    assert np.allclose(buffer.tree.get(np.arange(20)), 1.0)  # new transitions: the highest priority so far
    data = buffer.sample(64)
    assert data.observations.shape == (64, 3) and torch.all(buffer.last_weights == 1.0)  # uniform so far
    rewards = data.rewards.numpy().ravel()
    assert np.array_equal(data.observations[:, 0].numpy(), rewards)  # rows and envs stay paired
    buffer.update(np.where(buffer.last_slots == 7, 100.0, 1.0))  # one transition surprises the critic a hundredfold
    assert set(buffer.last_slots) == set(range(20))  # the stratified draw covered every slot: all are updated
    data = buffer.sample(256)
    hot = buffer.last_slots == 7
    share = (100 + 1e-6) ** 0.6 / ((100 + 1e-6) ** 0.6 + 19 * (1 + 1e-6) ** 0.6)  # p^alpha over the sum: 0.45
    assert abs(hot.mean() - share) < 0.07
    weights = buffer.last_weights.numpy().ravel()
    assert weights.max() == 1.0 and np.allclose(weights[hot], ((100 + 1e-6) / (1 + 1e-6)) ** (-0.6 * 0.4), rtol=1e-5)
    _fill(buffer, 1)
    assert buffer.tree.get(np.array([20]))[0] == pytest.approx(100.0 ** 0.6)  # the newest gets the maximum


def test_sampling_is_a_function_of_the_seed():
    a, b, c = _buffer(seed=3), _buffer(seed=3), _buffer(seed=4)
    for buffer in (a, b, c):
        _fill(buffer, 20)
        buffer.sample(32)
    assert np.array_equal(a.last_slots, b.last_slots) and not np.array_equal(a.last_slots, c.last_slots)


def test_improved_sac_trains_deterministically_and_saves_a_squashed_policy(tmp_path):
    import io
    import zipfile

    from learn.envs import EnvConfig
    from learn.policy import load_policy
    from learn.train import TrainConfig, train
    from twincell.spec import CellSpec, PlannerParams

    def weights(path):
        state = torch.load(io.BytesIO(zipfile.ZipFile(path).read("weights.pt")), weights_only=True)
        return list(state["actor"].values())

    config = TrainConfig(env=EnvConfig(spec=CellSpec(task="button_press"), planner=PlannerParams(mode="pure")),
                         algo="sac-per", steps=3000, seed=0, n_envs=4, checkpoint_every=10_000)
    a = train(config, tmp_path / "a", progress=False)
    b = train(config, tmp_path / "b", progress=False)
    assert all(torch.equal(x, y) for x, y in zip(weights(a["policy"]), weights(b["policy"])))
    policy = load_policy(a["policy"], "button_press")
    assert policy.meta["algo"] == "sac-per" and policy.meta["squash"] and policy.meta["mode"] == "pure"
