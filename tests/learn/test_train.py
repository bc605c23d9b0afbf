"""Training: the same seed gives the same policy, and a run leaves its curve, plot and summary."""

from __future__ import annotations

import io
import json
import zipfile

import torch

from learn.envs import EnvConfig
from learn.train import TrainConfig, train
from twincell.spec import CellSpec


def _weights(path) -> list[torch.Tensor]:
    state = torch.load(io.BytesIO(zipfile.ZipFile(path).read("weights.pt")), weights_only=True)
    return list(state["actor"].values())


def test_same_seed_same_policy_and_the_run_folder_is_complete(tmp_path):
    config = TrainConfig(env=EnvConfig(spec=CellSpec(task="button_press")), steps=12_000, seed=5, n_envs=16)
    a = train(config, tmp_path / "a", progress=False)
    b = train(config, tmp_path / "b", progress=False)
    assert all(torch.equal(x, y) for x, y in zip(_weights(a["policy"]), _weights(b["policy"])))
    assert a["cell_steps"] >= 12_000 and a["agent_steps"] <= a["cell_steps"]
    for name in ("learning_curve.csv", "learning_curve.png", "train.json"):
        assert (tmp_path / "a" / name).is_file()
    assert json.loads((tmp_path / "a" / "train.json").read_text())["env"]["task"] == "button_press"
    c = train(TrainConfig(env=EnvConfig(spec=CellSpec(task="button_press")), steps=12_000, seed=6, n_envs=16), tmp_path / "c",
              progress=False)
    assert not all(torch.equal(x, y) for x, y in zip(_weights(a["policy"]), _weights(c["policy"])))
    assert "init_sha256" not in a


def test_a_run_from_a_policy_file_records_which_file_it_was(tmp_path):
    from learn.policy import file_sha256

    first = train(TrainConfig(env=EnvConfig(spec=CellSpec(task="button_press")), steps=2048, seed=5, n_envs=16,
                              rollout=2048), tmp_path / "a", progress=False)
    sha = file_sha256(first["policy"])
    then = train(TrainConfig(env=EnvConfig(spec=CellSpec(task="button_press")), steps=2048, seed=5, n_envs=16,
                             rollout=2048, init=first["policy"]), tmp_path / "b", progress=False)
    assert then["init_sha256"] == sha
    assert json.loads((tmp_path / "b" / "train.json").read_text())["init_sha256"] == sha


def test_sac_trains_and_its_policy_loads_squashed(tmp_path):
    import numpy as np

    from learn.policy import load_policy

    summary = train(TrainConfig(env=EnvConfig(spec=CellSpec(task="button_press")), algo="sac", steps=2_500, seed=0, n_envs=4,
                                checkpoint_every=1_000), tmp_path / "sac", progress=False)
    policy = load_policy(summary["policy"], "button_press")
    action = policy.act(np.zeros(24, dtype=np.float32))
    assert policy.meta["squash"] and np.all(np.abs(action) < 1.0)
    checkpoints = sorted((tmp_path / "sac" / "checkpoints").glob("*.policy"))  # SAC's checkpoints are SAC's actor
    assert len(checkpoints) >= 2 and all(load_policy(c, "button_press").meta["squash"] for c in checkpoints)


def test_the_sweeps_hyper_parameters_change_the_training_and_are_recorded(tmp_path):
    """--learning-rate, --ent-coef and --rollout reach the learner (another policy from the same seed) and the run's
    summary and policy header say what they were; the defaults are the paper's settings, bit for bit."""
    import pytest

    from learn.policy import load_policy
    from twincell.errors import ConfigError

    env = EnvConfig(spec=CellSpec(task="button_press"), planner=EnvConfig().planner.__class__(mode="pure"))
    base = train(TrainConfig(env=env, steps=4096, seed=1, n_envs=16, rollout=2048), tmp_path / "base", progress=False)
    same = train(TrainConfig(env=env, steps=4096, seed=1, n_envs=16, rollout=2048, learning_rate=3e-4, ent_coef=0.0),
                 tmp_path / "same", progress=False)
    tuned = train(TrainConfig(env=env, steps=4096, seed=1, n_envs=16, rollout=2048, learning_rate=1e-3, ent_coef=0.01),
                  tmp_path / "tuned", progress=False)
    assert all(torch.equal(x, y) for x, y in zip(_weights(base["policy"]), _weights(same["policy"])))
    assert not all(torch.equal(x, y) for x, y in zip(_weights(base["policy"]), _weights(tuned["policy"])))
    assert tuned["learning_rate"] == 1e-3 and tuned["ent_coef"] == 0.01 and tuned["rollout"] == 2048
    assert load_policy(tuned["policy"], "button_press").meta["learning_rate"] == 1e-3
    with pytest.raises(ConfigError, match="rollout"):
        TrainConfig(env=env, n_envs=64, rollout=1000)
    with pytest.raises(ConfigError, match="learning-rate"):
        TrainConfig(env=env, learning_rate=2.0)


def test_cell_fidelity_is_recorded_where_set_and_only_the_kinematic_cell_takes_it(tmp_path):
    import pytest

    from learn.fidelity import CellFidelity
    from learn.policy import load_policy
    from twincell.errors import ConfigError

    env = EnvConfig(spec=CellSpec(task="button_press"))
    faithful = CellFidelity(collision_checks=4, speed_limit=True, contacts=True)
    swept = train(TrainConfig(env=env, steps=4096, seed=1, n_envs=16, rollout=2048, fidelity=faithful),
                  tmp_path / "swept", progress=False)
    plain = train(TrainConfig(env=env, steps=4096, seed=1, n_envs=16, rollout=2048), tmp_path / "plain", progress=False)
    meta = load_policy(swept["policy"], "button_press").meta
    assert swept["collision_checks"] == meta["collision_checks"] == 4 and swept["speed_limit"] is meta["speed_limit"] is True
    assert swept["contacts"] is meta["contacts"] is True
    plain_meta = load_policy(plain["policy"], "button_press").meta
    assert not {"collision_checks", "speed_limit", "contacts"} & (set(plain) | set(plain_meta))
    with pytest.raises(ConfigError, match="collision-checks"):
        CellFidelity(collision_checks=0)
    with pytest.raises(ConfigError, match="--collision-checks 4 --speed-limit --contacts .*kinematic cell"):
        TrainConfig(env=env, backend="twin", n_envs=2, fidelity=faithful)
