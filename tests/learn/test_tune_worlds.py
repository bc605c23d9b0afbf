"""Tuning on recorded worlds: the episodes a folder's catalog selects, a held-out split that does not depend on
order, a trial that re-runs each world under its parameters (the outcome whatif --world logged gives), and the
study's journal, report and held-out comparison through the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from learn.tune import TrialSpec
from learn.tune_worlds import evaluate_on_worlds, prepare, select_worlds, split_held_out
from twincell.cli import main
from twincell.errors import ConfigError

DATASETS = Path(__file__).resolve().parents[2] / "datasets"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("recorded")
    for name in ("drawer_open", "button_press", "collision"):
        shutil.copy(DATASETS / f"{name}.mcap", folder)
    return folder


def test_the_catalog_selects_finished_episodes_and_the_split_holds_for_any_order(recorded):
    refs = select_worlds(recorded)
    assert [Path(r.split("#")[0]).stem for r in refs] == ["button_press", "collision", "drawer_open"]
    assert select_worlds(recorded, ["task=drawer_open"]) == [str(recorded / "drawer_open.mcap") + "#0"]
    assert select_worlds(recorded / "collision.mcap") == [str(recorded / "collision.mcap") + "#0"]
    study, held = split_held_out(refs, 0.5)
    assert sorted(study + held) == refs
    assert split_held_out(list(reversed(refs)), 0.5) == (list(reversed(study)), list(reversed(held)))
    assert split_held_out(refs, 0.0) == (refs, [])
    with pytest.raises(ConfigError, match="no finished episode"):
        select_worlds(recorded, ["task=cube_push"])
    with pytest.raises(ConfigError, match=r"\[0, 1\)"):
        split_held_out(refs, 1.0)


def test_a_trial_re_runs_each_world_as_whatif_on_the_logged_world_does(recorded, capsys):
    log = str(recorded / "collision.mcap")
    kept, problems = prepare([f"{log}#0"])
    assert kept == [f"{log}#0"] and problems == []
    spec = TrialSpec(params={"D_T": 0.02, "D_F": 0.18, "D_S": 0.037}, iteration=0, stage="full", seed=0, steps=1000,
                     tasks=("pick_place",), episodes=1, eval_seed=0, out_dir="", worlds=(f"{log}#0",))
    same = evaluate_on_worlds(spec, jobs=1)
    assert same["tasks"]["pick_place"]["collision_rate"] == 1.0 and same["train_steps"] == 0  # the logged collision
    wider = evaluate_on_worlds(TrialSpec(**{**spec.__dict__, "params": {**spec.params, "D_T": 0.29}}), jobs=1)
    assert main(["whatif", log, "--world", "logged", "--set", "D_T=0.29", "--json"]) == 0
    whatif = json.loads(capsys.readouterr().out)["episodes"][0]["whatif"]
    m = wider["tasks"]["pick_place"]
    assert m["collision_rate"] == 0.0 and whatif["outcome"] != "collision"
    assert {"success": m["success_rate"], "overtime": m["overtime_rate"]}[whatif["outcome"]] == 1.0


def test_tune_on_recorded_worlds_writes_its_study_and_compares_on_held_out_episodes(recorded, tmp_path, capsys):
    storage = tmp_path / "worlds.journal"
    args = ["tune", "--worlds", str(recorded), "--where", "outcome=success", "--trials", "2", "--jobs", "1",
            "--held-out", "0.5", "--compare", "mine=0.2,0.2,0.03", "--storage", str(storage),
            "--report", str(tmp_path / "report"), "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["evaluations"] == 2 and summary["train_steps"] == 0
    study_tasks = set(summary["config"]["tasks"])
    held = summary["held_out"]
    assert set(held) == {"recorded worlds (this study's best)", "mine", "paper (§4.2.1)"}
    held_tasks = set(next(iter(held.values()))["tasks"])
    assert study_tasks | held_tasks == {"drawer_open", "button_press"} and not study_tasks & held_tasks
    assert held["paper (§4.2.1)"]["params"] == {"D_T": 0.29, "D_F": 0.18, "D_S": 0.037}
    text = (tmp_path / "report" / "summary.md").read_text()
    assert "recorded worlds" in text and "Held out: 1 recorded episodes" in text
    assert main(["tune", "--replay", str(storage), "--trial", "1", "--json"]) == 0  # nothing trained: the same
    assert json.loads(capsys.readouterr().out)["match"]


def test_a_study_may_tune_the_task_zone_too_and_the_paper_runs_its_own_switch(recorded, tmp_path, capsys, monkeypatch):
    import learn.tune_worlds as tw

    zones = []
    real = tw.evaluate_world
    monkeypatch.setattr(tw, "evaluate_world", lambda ref, params, task_zone=None, policy=None: (
        zones.append(params.get("task_zone", task_zone)), real(ref, params, task_zone, policy))[1])
    args = ["tune", "--worlds", str(recorded), "--where", "outcome=success", "--trials", "2", "--jobs", "1",
            "--range", "task_zone=0.05:0.3", "--held-out", "0.5", "--storage", str(tmp_path / "zone.journal"),
            "--report", str(tmp_path / "report"), "--json"]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    tuned = [r["params"]["task_zone"] for r in summary["trials"]]
    assert len(tuned) == 2 and all(0.05 <= z <= 0.3 for z in tuned)
    held = summary["held_out"]
    assert held["paper (§4.2.1)"]["params"]["task_zone"] == 0.0
    assert held["recorded worlds (this study's best)"]["params"]["task_zone"] == summary["best"]["params"]["task_zone"]
    assert zones[:2] == tuned and zones[-1] == 0.0  # each trial's own radius reached the re-run, the paper's last
    text = (tmp_path / "report" / "summary.md").read_text()
    assert "| task zone |" in text and f"{tuned[0]:.3f}" in text
