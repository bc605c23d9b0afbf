"""Policies outside twincell: the ONNX actor acts as the twincell policy does, on the observations the
planner logged, and the model says what it holds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from learn.onnx_export import (ACTION_LAYOUT, OBSERVATION_LAYOUT, OPSET, TOLERANCE, OnnxMismatch, check_observations,
                               export_onnx, onnx_actions)
from learn.policy import Actor, PolicyError, file_sha256, load_policy, write_policy
from learn.shipped import POLICY_DIR, read_manifest, shipped_policy
from planning.control import ACT_DIM, OBS_DIM, View, observation
from planning.transforms import down_pose
from replay.logged import LoggedSession
from twincell.cli import main

SHIPPED = sorted(read_manifest()["policies"])
DATASETS = POLICY_DIR.parents[1] / "datasets"


def logged_observations(task: str) -> np.ndarray:
    """Eq. 5 as the planner core fed it to the policy in the task's golden episode (its RL-mode decisions
    carry the observation), after checking that the episode ran this very policy."""
    log = LoggedSession(DATASETS / f"{task}.mcap", images=False)
    assert log.metadata["policy"]["sha256"] == file_sha256(shipped_policy(task))
    rows = [list(m.message.observation) for m in log.ordered("planner/decision") if len(m.message.observation)]
    return np.asarray(rows, dtype=np.float32)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("onnx")
    return {task: export_onnx(task, out / f"{task}.onnx") for task in SHIPPED}


@pytest.mark.parametrize("task", SHIPPED)
def test_the_onnx_actor_acts_as_the_twincell_policy_on_the_golden_episodes_observations(exported, task):
    observations = logged_observations(task)
    assert len(observations) >= 10
    policy = load_policy(shipped_policy(task), task)
    want = np.stack([policy.act(o) for o in observations])  # deterministic: no action noise
    got = onnx_actions(exported[task].output, observations)
    assert got.shape == (len(observations), ACT_DIM) and got.dtype == np.float32
    diff = np.abs(got - want).max()
    print(f"{task}: {len(observations)} logged observations, max |ONNX - twincell| = {diff:.3g}")
    assert diff <= TOLERANCE
    assert exported[task].max_abs_diff <= TOLERANCE and exported[task].checked == len(check_observations())


def test_the_model_says_what_it_holds(exported):
    result = exported["pick_place"]
    model = onnx.load(result.output)
    onnx.checker.check_model(model, full_check=True)
    props = {p.key: p.value for p in model.metadata_props}
    assert props["task"] == "pick_place" and props["algo"] == "ppo" and props["twincell.onnx_format"] == "1"
    assert props["policy_sha256"] == file_sha256(shipped_policy("pick_place")) == result.policy_sha256
    assert len(json.loads(props["observation_layout"])) == OBS_DIM
    assert len(json.loads(props["action_layout"])) == ACT_DIM
    assert json.loads(props["env"])["d_s"] == pytest.approx(0.037) and "0.037" in props["action_scale"]
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [OPSET]
    (inp,), (out,) = model.graph.input, model.graph.output
    assert (inp.name, out.name) == ("observation", "action")
    assert [d.dim_value or d.dim_param for d in inp.type.tensor_type.shape.dim] == ["batch", OBS_DIM]
    assert [d.dim_value or d.dim_param for d in out.type.tensor_type.shape.dim] == ["batch", ACT_DIM]


def test_the_same_policy_exports_to_the_same_bytes(exported, tmp_path):
    again = export_onnx("pick_place", tmp_path / "again.onnx")
    assert Path(again.output).read_bytes() == Path(exported["pick_place"].output).read_bytes()


def test_the_observation_layout_names_eq5_as_planning_computes_it():
    names = [entry.split(":")[0] for entry in OBSERVATION_LAYOUT]
    tcp = down_pose(np.array([0.50, 0.10, 0.30]))
    view = View(tcp_pose=tcp, grasp_pose=down_pose(np.array([0.40, -0.05, 0.05])), obstacle_pose=None,
                goal_position=np.array([0.35, 0.20, 0.0]), d_ro=0.06, d_gt=2.0, d_gp=0.3, stage=0)
    obs = dict(zip(names, observation(view)))
    assert obs["gripper_x"] == pytest.approx((0.50 - 0.35) / 0.3) and obs["gripper_z"] == pytest.approx(0.5)
    assert obs["gripper_rx"] == obs["gripper_ry"] == obs["gripper_rz"] == pytest.approx(0.0, abs=1e-7)
    assert obs["target_y"] == pytest.approx(-0.05 / 0.3) and obs["target_z"] == pytest.approx(-0.1 / 0.3)
    assert obs["obstacle_z"] == pytest.approx((1.0 - 0.15) / 0.3) and obs["obstacle_rz"] == 0.0
    assert obs["place_y"] == pytest.approx(0.2 / 0.3) and obs["place_z"] == pytest.approx(-0.5)
    assert (obs["d_ro"], obs["d_gt"], obs["d_gp"]) == pytest.approx((0.2, 3.0, 1.0))
    assert [a.split(":")[0] for a in ACTION_LAYOUT] == ["dx", "dy", "dz", "dRx", "dRy", "dRz", "gripper"]


def test_a_squashed_sac_actor_is_exported_with_its_tanh(tmp_path):
    torch.manual_seed(0)
    actor = Actor(OBS_DIM, ACT_DIM, [16], "relu")
    with torch.no_grad():
        actor.mean.weight.mul_(20.0)  # means well beyond ±1: tanh and clip differ there
    header = {"format": 1, "obs_dim": OBS_DIM, "act_dim": ACT_DIM, "hidden": [16], "activation": "relu",
              "squash": True, "task": "cube_push", "algo": "sac", "mode": "adaptive", "env": {"d_s": 0.037}}
    path = write_policy(tmp_path / "sac.policy", header, {"actor": actor.state_dict()})
    result = export_onnx(str(path))
    assert result.output == str(tmp_path / "sac.onnx") and result.algo == "sac"
    observations = check_observations()
    got = onnx_actions(result.output, observations)
    policy = load_policy(path)
    assert np.abs(got - np.stack([policy.act(o) for o in observations])).max() <= TOLERANCE
    raw = actor(torch.from_numpy(observations)).detach().numpy()
    assert np.abs(raw).max() > 3 and np.abs(got - np.clip(raw, -1, 1)).max() > 0.05  # the tanh is there


def test_a_model_that_disagrees_with_the_policy_is_refused_and_not_written(tmp_path, monkeypatch):
    import learn.onnx_export as onnx_export

    def off_by_a_little(model, observations):
        actions = onnx_actions(model, observations)
        actions[5, 2] += 1e-3
        return actions

    monkeypatch.setattr(onnx_export, "onnx_actions", off_by_a_little)
    with pytest.raises(OnnxMismatch, match="disagrees with the twincell policy by 0.001.*observation 5.*nothing was"):
        export_onnx("drawer_open", tmp_path / "bad.onnx")
    assert not (tmp_path / "bad.onnx").exists()


def test_a_policy_that_is_neither_a_file_nor_a_shipped_task_is_refused_with_the_choices():
    with pytest.raises(PolicyError, match="neither a policy file nor a shipped policy's task.*button_press, cube_push"):
        export_onnx("pick-place")


def test_the_cli_writes_the_model_and_reports_it_as_json(tmp_path, capsys):
    out = tmp_path / "models" / "cube_push.onnx"
    assert main(["policy", "export", "cube_push", "--onnx", "-o", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["output"] == str(out) and out.is_file() and report["bytes"] == out.stat().st_size
    assert report["task"] == "cube_push" and report["max_abs_diff"] <= TOLERANCE
    assert main(["policy", "export", "no_such_task", "--onnx"]) == 2
    assert "neither a policy file nor a shipped policy's task" in capsys.readouterr().err


def test_the_docs_way_into_stable_baselines3_predicts_the_same_actions(exported):
    """docs/learning.md's recipe: a PPO model whose policy is the file's actor, critic and action noise."""
    import gymnasium as gym
    from stable_baselines3 import PPO

    from learn.policy import warm_start

    policy = load_policy(shipped_policy("pick_place"), "pick_place")
    model = PPO("MlpPolicy", gym.make("twincell/PickPlace-v0"), policy_kwargs={"net_arch": policy.meta["hidden"]},
                device="cpu")
    warm_start(model.policy, policy)
    observations = logged_observations("pick_place")
    sb3, _ = model.predict(observations, deterministic=True)
    assert np.abs(sb3 - onnx_actions(exported["pick_place"].output, observations)).max() <= TOLERANCE
    assert np.allclose(model.policy.log_std.exp().detach().numpy(), policy.meta["action_std"])
