"""The BO tuner: the pure core by hand, the study with a synthetic trial function (determinism, resume
after a real SIGKILL, crashes, storage checks), and one tiny real training replayed exactly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from learn.tune import (SearchSpace, StudyMismatch, TrialSpec, TuneConfig, Weights, converged, derived_seed,
                        initial_design, mean_metrics, open_study, promote, replay_trial, tune, within_of_best, y_bo,
                        zone_of)
from learn.tune_testing import synthetic_trial
from twincell.errors import ConfigError, UnknownNameError

REPO = Path(__file__).resolve().parents[2]
SYNTH = dict(tasks=("pick_place", "cube_push"), steps=20_000, short_steps=5_000)


# -- the pure core ------------------------------------------------------------------------------
def test_y_bo_is_eq_19_with_the_papers_weights():
    paper = {"success_rate": 0.982, "overtime_rate": 0.010, "collision_rate": 0.008}
    assert y_bo(paper) == pytest.approx(-0.982 + 0.5 * 0.010 + 5 * 0.008)
    assert y_bo({"success_rate": 1, "overtime_rate": 0, "collision_rate": 0}) == -1
    assert y_bo({"success_rate": 0, "overtime_rate": 0, "collision_rate": 1}) == 5
    assert y_bo(paper, Weights(-2, 0, 0)) == pytest.approx(-1.964)


def test_mean_metrics_average_over_tasks():
    rows = {"a": {"success_rate": 1.0, "overtime_rate": 0.0, "collision_rate": 0.0},
            "b": {"success_rate": 0.5, "overtime_rate": 0.2, "collision_rate": 0.3}}
    assert mean_metrics(rows) == {"success_rate": 0.75, "overtime_rate": 0.1, "collision_rate": 0.15}


def test_convergence_rule():
    initial = [0.0, 10.0, 5.0, 3.0, 7.0, 2.0, 8.0]  # range 10 -> the window must lie within 0.5
    assert not converged(initial)  # no BO iteration yet
    assert not converged(initial + [1.0, 1.2])  # only two BO iterations
    assert converged(initial + [1.0, 1.2, 1.5])
    assert not converged(initial + [1.0, 1.2, 1.51])
    assert converged(initial + [9.0, 1.0, 1.2, 1.5])  # the last three count, not the first
    assert not converged(initial + [1.0, 1.2, 1.5], window=4)
    assert converged([1.0] * 10)  # no spread at all


def test_initial_design_is_a_latin_hypercube_over_the_box():
    space = SearchSpace()
    points = initial_design(space, 7, seed=0)
    assert len(points) == 7
    for name in ("D_T", "D_F", "D_S"):
        low, high = getattr(space, name)
        strata = sorted(int((p[name] - low) / (high - low) * 7) for p in points)
        assert strata == list(range(7)), name  # one point in each seventh of every range
        centres = sorted((p[name] - low) / (high - low) * 7 % 1 for p in points)
        assert np.allclose(centres, 0.5, atol=1e-4)  # at the stratum's centre
    assert initial_design(space, 7, seed=0) == points
    assert initial_design(space, 7, seed=1) != points
    narrow = initial_design(SearchSpace(D_T=(0.2, 0.3)), 7, seed=0)
    assert all(0.2 <= p["D_T"] <= 0.3 for p in narrow)


def test_promotion_is_successive_halving():
    assert promote(5.0, [5.0])  # the first trial goes on
    assert promote(1.0, [2.0, 1.0]) and not promote(2.0, [1.0, 2.0])  # fewer than eta: only the best
    values = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]  # six values, eta 3: the best two
    assert promote(0.2, values) and not promote(0.3, values)
    assert promote(0.3, values, eta=2)


def test_derived_seeds_and_within_five_percent():
    assert derived_seed(0, 3, 0) == derived_seed(0, 3, 0)
    assert len({derived_seed(0, k, s) for k in range(20) for s in range(2)}) == 40
    assert within_of_best([-0.5, -0.9, -0.97, -1.0], -1.0) == 3
    assert within_of_best([-1.0], -1.0) == 1


# -- configuration errors -----------------------------------------------------------------------
def test_bad_ranges_weights_and_options_are_clear_errors():
    with pytest.raises(ConfigError, match="inverted"):
        SearchSpace(D_T=(0.4, 0.1))
    with pytest.raises(ConfigError, match="inverted"):
        SearchSpace.parse(["D_F=0.3:0.3"])
    with pytest.raises(UnknownNameError, match="D_X"):
        SearchSpace.parse(["D_X=0.1:0.2"])
    with pytest.raises(ConfigError, match="NAME=LOW:HIGH"):
        SearchSpace.parse(["D_T=abc"])
    with pytest.raises(ConfigError, match="D_S must lie"):
        SearchSpace(D_S=(0.02, 0.5))
    with pytest.raises(ConfigError, match="must be a number"):
        Weights.parse(["-1", "x", "5"])
    with pytest.raises(ConfigError, match="finite number"):
        Weights(success="-1")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="finite number"):
        Weights(collide=float("nan"))
    with pytest.raises(UnknownNameError):
        TuneConfig(tasks=("juggling",))
    with pytest.raises(ConfigError, match="short-steps"):
        TuneConfig(steps=10_000, short_steps=10_000)
    with pytest.raises(ConfigError, match="unknown tune config keys"):
        TuneConfig.from_dict({"seeds": 3})
    config = TuneConfig(**SYNTH)
    assert TuneConfig.from_dict(config.to_dict()) == config


def test_a_storage_file_of_another_study_is_refused(tmp_path):
    path = tmp_path / "study.journal"
    tune(TuneConfig(**SYNTH, trials=2, seed=0), path, trial_fn=synthetic_trial)
    with pytest.raises(StudyMismatch, match="seed 0.*asks for 1"):
        tune(TuneConfig(**SYNTH, trials=3, seed=1), path, trial_fn=synthetic_trial)
    with pytest.raises(StudyMismatch, match="space"):
        tune(TuneConfig(**SYNTH, trials=3, space=SearchSpace(D_T=(0.2, 0.4))), path, trial_fn=synthetic_trial)
    junk = tmp_path / "junk.journal"
    junk.write_text("not a journal\n")
    with pytest.raises(ConfigError, match="not an Optuna journal"):
        open_study(TuneConfig(**SYNTH), junk)
    import optuna
    from optuna.storages.journal import JournalFileBackend

    other = tmp_path / "other.journal"
    optuna.create_study(study_name="someone-else", storage=optuna.storages.JournalStorage(JournalFileBackend(str(other))))
    with pytest.raises(ConfigError, match="someone-else"):
        open_study(TuneConfig(**SYNTH), other)


# -- the study ----------------------------------------------------------------------------------
def _sequence(summary: dict) -> list[tuple]:
    return [(r["number"], r["params"], r["value"], r.get("fidelity")) for r in summary["trials"]]


def test_serial_study_is_deterministic_and_finds_the_optimum(tmp_path):
    config = TuneConfig(**SYNTH, trials=14)
    a = tune(config, tmp_path / "a.journal", trial_fn=synthetic_trial)
    b = tune(config, tmp_path / "b.journal", trial_fn=synthetic_trial)
    assert _sequence(a) == _sequence(b)
    design = initial_design(config.space, 7, config.seed)
    assert [r["params"] for r in a["trials"][:7]] == design
    assert len(a["trials"]) > 7  # the GP proposed
    assert {r["fidelity"] for r in a["trials"]} == {"short", "full"}  # some promoted, some not
    best = a["best"]
    assert best["fidelity"] == "full"
    assert best["value"] < min(r["value"] for r in a["trials"][:7])  # BO beat the initial design
    assert abs(best["params"]["D_T"] - 0.29) < 0.08 and abs(best["params"]["D_S"] - 0.037) < 0.008
    if a["converged"]:
        values = [r["value"] for r in a["trials"]]
        assert converged(values) and not converged(values[:-1])  # stopped at the first converged iteration
    full = [r for r in a["trials"] if r["fidelity"] == "full"]
    assert a["train_steps"] == 2 * (5_000 * len(a["trials"]) + 15_000 * len(full))
    # a different seed gives a different study
    c = tune(TuneConfig(**SYNTH, trials=9, seed=1), tmp_path / "c.journal", trial_fn=synthetic_trial)
    assert [r["params"] for r in c["trials"]] != [r["params"] for r in a["trials"][:9]]


def test_the_task_zone_is_a_fourth_dimension_only_when_asked(tmp_path):
    plain = SearchSpace()
    assert plain.names == ("D_T", "D_F", "D_S") and "task_zone" not in TuneConfig().identity()["space"]
    zoned = SearchSpace.parse(["task_zone=0:0.3"])
    assert zoned.names == ("D_T", "D_F", "D_S", "task_zone") and zoned.task_zone == (0.0, 0.3)
    design = initial_design(zoned, 7, 0)
    levels = sorted(p["task_zone"] for p in design)
    np.testing.assert_allclose(levels, [0.3 * (k + 0.5) / 7 for k in range(7)], atol=1e-6)  # one per stratum
    config = TuneConfig(**SYNTH, trials=9, space=zoned)
    summary = tune(config, tmp_path / "zone.journal", trial_fn=synthetic_trial)
    assert all(0.0 <= r["params"]["task_zone"] <= 0.3 for r in summary["trials"]) and len(summary["trials"]) == 9
    assert summary["config"]["space"]["task_zone"] == [0.0, 0.3]
    assert TuneConfig.from_dict(summary["config"]).space == zoned
    with pytest.raises(StudyMismatch, match="space"):  # a zoned study is another study than a plain one
        open_study(TuneConfig(**SYNTH, trials=9), tmp_path / "zone.journal")
    spec = TrialSpec(params={"D_T": 0.3, "D_F": 0.2, "D_S": 0.03, "task_zone": 0.12}, iteration=0, stage="full", seed=0,
                     steps=1000, tasks=("pick_place",), episodes=1, eval_seed=0, out_dir="", task_zone=0.15)
    assert zone_of(spec) == 0.12 and zone_of(TrialSpec(**{**spec.__dict__, "params": {"D_T": 0.3}})) == 0.15
    with pytest.raises(ConfigError, match="give one of them"):
        TuneConfig(space=zoned, task_zone=0.15)
    with pytest.raises(ConfigError, match=r"task_zone.*\[0, 1\]"):
        SearchSpace.parse(["task_zone=-0.1:0.3"])
    with pytest.raises(UnknownNameError):
        SearchSpace.parse(["zone=0:0.3"])


def _run_killed(storage: Path, kill_at: int, trials: int) -> subprocess.CompletedProcess:
    script = textwrap.dedent(f"""
        from learn.tune import TuneConfig, tune
        from learn.tune_testing import synthetic_trial
        tune(TuneConfig(tasks=("pick_place", "cube_push"), steps=20_000, short_steps=5_000, trials={trials}),
             {str(storage)!r}, trial_fn=synthetic_trial)
    """)
    env = {**os.environ, "TWINCELL_TUNE_KILL_AT": str(kill_at)}
    return subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, timeout=120)


def test_a_killed_study_resumes_with_the_parameters_it_would_have_had(tmp_path):
    config = TuneConfig(**SYNTH, trials=12)
    unkilled = tune(config, tmp_path / "whole.journal", trial_fn=synthetic_trial)
    storage = tmp_path / "killed.journal"
    first = _run_killed(storage, kill_at=3, trials=12)  # SIGKILL inside iteration 3
    assert first.returncode == -9, first.stderr.decode()[-2000:]
    second = _run_killed(storage, kill_at=9, trials=12)  # resumes at 3, killed again in the GP phase
    assert second.returncode == -9, second.stderr.decode()[-2000:]
    import optuna

    from learn.tune import _journal

    study = optuna.load_study(study_name="twincell-tune", storage=_journal(storage))
    interrupted = [t.user_attrs["iteration"] for t in study.trials if t.user_attrs.get("interrupted")]
    running = [t.user_attrs["iteration"] for t in study.trials if t.state.name == "RUNNING"]
    assert interrupted == [3] and running == [9]  # the second kill is marked when the study resumes
    resumed = tune(config, storage, trial_fn=synthetic_trial)
    assert _sequence(resumed) == _sequence(unkilled)
    assert resumed["trials"][3]["params"] == unkilled["trials"][3]["params"]
    assert resumed["trials"][9]["params"] == unkilled["trials"][9]["params"]  # a GP proposal, after a restart


def test_a_kill_between_enqueue_and_ask_leaves_no_stray_point(tmp_path):
    config = TuneConfig(**SYNTH, trials=9)
    storage = tmp_path / "s.journal"
    tune(TuneConfig(**SYNTH, trials=2), storage, trial_fn=synthetic_trial)
    study = open_study(config, storage)
    study.enqueue_trial(initial_design(config.space, 7, 0)[2], user_attrs={"design": "initial"})  # then killed
    resumed = tune(config, storage, trial_fn=synthetic_trial)
    whole = tune(config, tmp_path / "whole.journal", trial_fn=synthetic_trial)
    assert _sequence(resumed) == _sequence(whole)


def test_a_crashed_trial_is_logged_with_its_error_and_the_study_goes_on(tmp_path, monkeypatch):
    monkeypatch.setenv("TWINCELL_TUNE_CRASH_AT", "2")
    summary = tune(TuneConfig(**SYNTH, trials=9), tmp_path / "s.journal", trial_fn=synthetic_trial)
    assert len(summary["trials"]) == 9
    crashed = summary["trials"][2]
    assert crashed["state"] == "FAIL" and crashed["value"] is None
    assert "synthetic crash in iteration 2" in crashed["error"]
    assert all(r["state"] == "COMPLETE" for i, r in enumerate(summary["trials"]) if i != 2)
    assert summary["trials"][3]["params"] == initial_design(SearchSpace(), 7, 0)[3]
    # a resumed run does not re-run the failure: it is an iteration like any other
    again = tune(TuneConfig(**SYNTH, trials=10), tmp_path / "s.journal", trial_fn=synthetic_trial)
    assert len(again["trials"]) == 10 and again["trials"][2]["state"] == "FAIL"


def test_a_trial_function_returning_nonsense_fails_that_trial(tmp_path):
    summary = tune(TuneConfig(**SYNTH, trials=2), tmp_path / "s.journal", trial_fn=lambda spec: {"oops": 1})
    assert [r["state"] for r in summary["trials"]] == ["FAIL", "FAIL"]
    assert "expected a dict with 'tasks'" in summary["trials"][0]["error"]


def test_report_draws_fig_8_and_a_summary(tmp_path):
    from learn.tune_report import write_report

    summary = tune(TuneConfig(**SYNTH, trials=9), tmp_path / "s.journal", trial_fn=synthetic_trial)
    paths = write_report(summary, tmp_path / "report", strict=True)
    names = sorted(p.name for p in paths)
    assert names == ["summary.md", "tuning_metrics.png", "tuning_objective.png", "tuning_params.png"]
    assert all(p.stat().st_size > 1000 for p in paths if p.suffix == ".png")
    text = (tmp_path / "report" / "summary.md").read_text()
    assert text.count("\n| ") >= 9 and f"iteration {summary['best']['number']}" in text


# -- real training ------------------------------------------------------------------------------
@pytest.mark.slow
def test_real_training_trial_replays_exactly(tmp_path):
    config = TuneConfig(tasks=("button_press",), trials=2, steps=2_000, short_steps=1_000, episodes=8)
    storage = tmp_path / "real.journal"
    summary = tune(config, storage)
    assert len(summary["trials"]) == 2 and all(r["state"] == "COMPLETE" for r in summary["trials"])
    first = summary["trials"][0]
    assert first["fidelity"] == "full"  # the first trial is always promoted
    assert first["train_steps"] >= 2_000 and first["eval_steps"] > 0
    assert (Path(str(storage) + ".trials") / "iter_000" / "full" / "button_press" / "policy.policy").exists()
    result = replay_trial(storage, 0, out_dir=tmp_path / "replay")  # both stages, the second warm-started
    assert result["match"], result["differences"]
    assert result["replayed_metrics"] == first["metrics"]


@pytest.mark.slow
def test_cli_tune_json_and_errors(tmp_path):
    storage = tmp_path / "cli.journal"
    cmd = [sys.executable, "-m", "twincell.cli", "tune", "--tasks", "button_press", "--trials", "1",
           "--steps-per-trial", "1000", "--episodes", "4", "--storage", str(storage), "--json"]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    data = json.loads(out.stdout.strip().splitlines()[-1])
    assert set(data["trials"][0]["params"]) == {"D_T", "D_F", "D_S"}
    assert set(data["trials"][0]["metrics"]) >= {"success_rate", "overtime_rate", "collision_rate", "tasks"}
    assert data["best"]["number"] == 0
    shown = subprocess.run([sys.executable, "-m", "twincell.cli", "tune", "--show", str(storage), "--json"], cwd=REPO,
                           capture_output=True, text=True, timeout=60)
    assert json.loads(shown.stdout.strip().splitlines()[-1])["trials"] == data["trials"]
    bad = subprocess.run([*cmd[:-1], "--steps-per-trial", "2000"], cwd=REPO, capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "steps 1000" in bad.stderr
    inverted = subprocess.run([sys.executable, "-m", "twincell.cli", "tune", "--range", "D_T=0.4:0.1",
                               "--storage", str(tmp_path / "x.journal")], cwd=REPO, capture_output=True, text=True)
    assert inverted.returncode == 2 and "inverted" in inverted.stderr and not (tmp_path / "x.journal").exists()
