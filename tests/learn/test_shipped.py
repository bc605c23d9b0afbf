"""The shipped policies: one per task, matching the manifest, loadable, and used by `twincell eval`."""

from __future__ import annotations

import json
import shutil

import pytest

from learn.policy import file_sha256, load_policy
from learn.shipped import POLICY_DIR, read_manifest, shipped_policy
from twin.tasks import TASKS
from twincell.cli import main


@pytest.mark.parametrize("task", sorted(TASKS))
def test_every_task_has_a_shipped_policy_matching_its_manifest(task):
    entry = read_manifest()["policies"][task]
    path = shipped_policy(task)
    assert file_sha256(path) == entry["sha256"]
    policy = load_policy(path, task)
    assert policy.meta["mode"] == "adaptive" and policy.meta["env"]["d_t"] == pytest.approx(0.29)
    assert entry["cell_steps"] <= 1_000_000
    assert entry["command"].startswith("python -m learn.ship") and entry["commands"]
    assert entry["evaluation"]["episodes"] == 200


def test_eval_without_policy_uses_the_shipped_one(capsys):
    assert main(["eval", "--task", "button_press", "--episodes", "2", "--workers", "1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["task"] == "button_press" and result["episodes"] == 2


def test_a_missing_shipped_policy_says_how_to_make_one(monkeypatch, tmp_path):
    import learn.shipped as shipped

    monkeypatch.setattr(shipped, "MANIFEST", tmp_path / "manifest.json")
    with pytest.raises(Exception, match="twincell train --task cube_push"):
        shipped.shipped_policy("cube_push")
    assert POLICY_DIR.is_dir()


def test_every_shipped_baseline_matches_its_manifest_and_was_trained_as_its_method_says():
    """Table 2's baselines (``learn/policies/baselines/METHOD``): each file is the manifest's, its mode and algorithm
    are the method's, its training command is recorded and its learning curve ships beside it."""
    from learn.shipped import BASELINES, METHODS, method_dir

    shipped = [(m, t) for m in METHODS if m != "adaptive_ppo" for t in read_manifest(m)["policies"]]
    if not BASELINES.is_dir():
        pytest.skip("no baseline shipped yet")
    assert shipped, f"{BASELINES} holds no manifest entry"
    for method, task in shipped:
        entry = read_manifest(method)["policies"][task]
        path = method_dir(method) / entry["file"]
        assert file_sha256(path) == entry["sha256"] and entry["method"] == method
        meta = load_policy(path, task).meta
        assert meta["mode"] == ("pure" if "pure" in METHODS[method] else "adaptive")
        assert "twincell train" in entry["commands"][0] and "learn.ship --method " + method in entry["command"]
        assert (method_dir(method) / f"{task}_learning_curve.csv").is_file()
        assert entry["evaluation"]["episodes"] == 200


def test_every_shipped_scenario_policy_was_trained_in_its_scenario():
    """Table 3's cells (``learn/policies/scenarios/OBSTACLE_MOTION``) and the 1D policies: each file is its manifest's,
    adaptive PPO trained on that obstacle and motion, its command names them, its learning curve ships beside it."""
    from learn.shipped import SCENARIOS, method_dir

    cells = [(s, t) for s in SCENARIOS for t in read_manifest("adaptive_ppo", s)["policies"]]
    if not cells:
        pytest.skip("no scenario shipped yet")
    for scenario, task in cells:
        entry = read_manifest("adaptive_ppo", scenario)["policies"][task]
        path = method_dir("adaptive_ppo", scenario) / entry["file"]
        assert file_sha256(path) == entry["sha256"], f"{scenario}/{task}"
        env = load_policy(path, task).meta["env"]
        obstacle, motion = SCENARIOS[scenario]
        assert (env["mode"], env["obstacle"], env["motion"]) == ("adaptive", obstacle, motion)
        assert f"--obstacle {obstacle} --motion {motion}" in entry["command"]
        # the switch it trained on: the paper's (task zone 0) unless its command names the zone (learn.ship --task-zone)
        zone = entry["command"].split("--task-zone ")[1].split()[0] if "--task-zone" in entry["command"] else "0"
        assert env["task_zone"] == float(zone), f"{scenario}/{task}: trained with task zone {env['task_zone']}"
        assert (method_dir("adaptive_ppo", scenario) / f"{task}_learning_curve.csv").is_file()
        assert entry["evaluation"]["episodes"] == 200
    for task in read_manifest()["policies"]:  # Fig. 9's adaptive-PPO curves
        assert (POLICY_DIR / f"{task}_learning_curve.csv").is_file() or task == "pick_place"


def test_table_3_scenarios_ship_beside_the_1d_policies_and_bad_names_are_refused():
    from learn.shipped import POLICY_DIR as root
    from learn.shipped import method_dir, scenario_name
    from twincell.errors import ConfigError, UnknownNameError

    assert scenario_name("plate", "1d") is None and scenario_name("bar", "1d") == "bar_1d"
    assert method_dir("adaptive_ppo", "plate_2d") == root / "scenarios" / "plate_2d"
    assert method_dir("adaptive_ppo") == root and method_dir("ppo") == root / "baselines" / "ppo"
    with pytest.raises(ConfigError, match="adaptive PPO only"):
        method_dir("sac", "bar_1d")
    with pytest.raises(UnknownNameError):
        method_dir("adaptive_ppo", "bar_2d")
    with pytest.raises(UnknownNameError):
        method_dir("ddpg")
    assert read_manifest("adaptive_ppo", "plate_3d")["policies"] == {} or (root / "scenarios" / "plate_3d").is_dir()


def test_a_shipped_learning_curve_keeps_its_ends_and_at_most_400_rows(tmp_path):
    import csv

    from learn.ship import thin_curve

    source = tmp_path / "curve.csv"
    source.write_text("cell_steps,success_rate\n" + "".join(f"{64 * k},{k / 12000}\n" for k in range(12000)))
    rows = list(csv.DictReader(thin_curve(source, tmp_path / "thin.csv").read_text().splitlines()))
    assert len(rows) == 400 and rows[0]["cell_steps"] == "0" and rows[-1]["cell_steps"] == str(64 * 11999)
    steps = [int(r["cell_steps"]) for r in rows]
    assert steps == sorted(steps) and max(b - a for a, b in zip(steps, steps[1:])) <= 64 * 31
    short = tmp_path / "short.csv"
    short.write_text("cell_steps,success_rate\n0,0\n64,1\n")
    assert len(list(csv.DictReader(thin_curve(short, tmp_path / "same.csv").read_text().splitlines()))) == 2


def test_a_runs_own_evaluation_is_taken_only_for_its_task_size_and_a_policy_no_newer(tmp_path):
    import os

    from learn.ship import _evaluation_of

    policy, evaluated = tmp_path / "policy.policy", tmp_path / "eval.json"
    policy.write_bytes(b"weights")
    evaluated.write_text(json.dumps({"task": "cube_push", "episodes": 200, "success_rate": 0.99}))
    assert _evaluation_of(evaluated, policy, "cube_push", 200)["success_rate"] == 0.99
    with pytest.raises(SystemExit, match="not pick_place over 200"):
        _evaluation_of(evaluated, policy, "pick_place", 200)
    os.utime(policy, (evaluated.stat().st_mtime + 10,) * 2)  # the policy was written again after its evaluation
    with pytest.raises(SystemExit, match="older than"):
        _evaluation_of(evaluated, policy, "cube_push", 200)


def _finished_run(path, command: str, source, **summary) -> None:
    """A run folder as ``twincell train`` leaves it (a policy, its curve, train.json) and its own 2-episode
    evaluation."""
    path.mkdir(parents=True)
    shutil.copyfile(source, path / "policy.policy")
    (path / "learning_curve.csv").write_text("cell_steps,agent_steps,episodes,success_rate,wall_s\n1000,900,4,0.5,1.5\n"
                                             "2000,1800,9,0.75,3.0\n")
    env = {"task": "button_press", "mode": "pure", "obstacle": "plate", "motion": "1d"}
    (path / "train.json").write_text(json.dumps({"task": "button_press", "algo": "ppo", "mode": "pure",
                                                 "cell_steps": 2000, "wall_clock_s": 3.0, "env": env,
                                                 "command": command, **summary}))
    (path / "eval.json").write_text(json.dumps({"task": "button_press", "episodes": 2, "success_rate": 0.5}))


def test_a_fine_tune_of_the_shipped_file_ships_as_its_recipe_then_the_run(tmp_path, monkeypatch):
    import learn.shipped
    from learn.ship import ship_run

    monkeypatch.setattr(learn.shipped, "BASELINES", tmp_path / "baselines")
    folder = tmp_path / "baselines" / "ppo"
    folder.mkdir(parents=True)
    source = POLICY_DIR / "baselines" / "ppo" / "button_press.policy"
    shipped = folder / "button_press.policy"
    shutil.copyfile(source, shipped)
    (folder / "button_press_learning_curve.csv").write_text("cell_steps,agent_steps,episodes,success_rate,wall_s\n"
                                                            "1000,1000,5,0.25,2.0\n")
    before = {"file": "button_press.policy", "sha256": file_sha256(source), "commands": ["twincell train A"],
              "command": "twincell train A; then ship", "cell_steps": 1000, "wall_clock_s": 2.0,
              "cell_steps_by_stage": {"kinematic": 1000, "twin": 0}, "env": {"mode": "pure"}}
    (folder / "manifest.json").write_text(json.dumps({"policies": {"button_press": before}}))

    def ship(run):
        entry = ship_run("button_press", "ppo", run, 2, None, run / "eval.json")
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["policies"]["button_press"] = entry  # as learn.ship's main writes it
        (folder / "manifest.json").write_text(json.dumps(manifest))
        return entry

    fine = f"twincell train --task button_press --mode pure --backend twin --steps 2000 --init {shipped} -o R --json"
    tuned = POLICY_DIR / "baselines" / "ppo" / "drawer_open.policy"  # stands for the fine-tune's output
    _finished_run(tmp_path / "fine", fine, tuned, init_sha256=file_sha256(source))
    entry = ship(tmp_path / "fine")
    assert entry["commands"] == ["twincell train A", fine]
    assert entry["cell_steps"] == 3000 and entry["cell_steps_by_stage"] == {"kinematic": 1000, "twin": 2000}
    assert entry["wall_clock_s"] == 5.0 and "twin" in entry["reproducible"]
    assert entry["command"].startswith(before["command"] + "; then " + fine)
    curve = (folder / "button_press_learning_curve.csv").read_text().splitlines()
    assert curve[1:] == ["1000,1000,5,0.25,2.0", "2000,1900,9,0.5,3.5", "3000,2800,14,0.75,5"]  # carried on
    with pytest.raises(SystemExit, match="shipped button_press policy already"):
        ship(tmp_path / "fine")  # the same run again would chain the recipe onto itself

    # started from another file than the one shipped now: the run alone is the recipe
    alone = f"twincell train --task button_press --mode pure --steps 2000 --init {shipped} -o R --json"
    _finished_run(tmp_path / "alone", alone, source, init_sha256="0" * 64)
    entry = ship(tmp_path / "alone")
    assert entry["commands"] == [alone] and entry["cell_steps_by_stage"] == {"kinematic": 2000, "twin": 0}


def test_ship_passes_the_learners_settings_to_training_and_refuses_them_without_one(monkeypatch, capsys):
    import argparse
    import sys

    from learn import ship

    args = argparse.Namespace(learning_rate=1e-3, ent_coef=None, rollout=20480)
    assert ship._hyper_flags(args) == ("--learning-rate", "0.001", "--rollout", "20480")
    monkeypatch.setattr(sys, "argv", ["ship", "--tasks", "button_press", "--eval-only", "--learning-rate", "1e-3"])
    with pytest.raises(SystemExit) as exit_:
        ship.main()
    assert exit_.value.code == 2 and "leave them out with --from and --eval-only" in capsys.readouterr().err
