"""``--ray``: the study's trials on a real Ray head (2 CPUs, loopback), with the synthetic trial function.

The head is ``replay.fleet.local_ray_head``'s (``ray start --head --block`` in a session of its own, stopped
with everything it started), the one the fleet's benchmark and tests use.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from learn.tune import TuneConfig, initial_design, replay_trial
from learn.tune_testing import synthetic_trial

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ray_head():
    pytest.importorskip("ray.tune")
    import ray

    from replay.fleet import local_ray_head

    with local_ray_head(num_cpus=2) as address:
        ray.init(address=address, log_to_driver=False)
        try:
            assert ray.cluster_resources().get("CPU") == 2
        finally:
            ray.shutdown()
        yield address


def test_ray_study_runs_trials_in_parallel_and_logs_them(ray_head, tmp_path, monkeypatch):
    from learn.tune_ray import tune_ray

    monkeypatch.setenv("TWINCELL_TUNE_CRASH_AT", "4")  # reaches the workers through the runtime env
    monkeypatch.setenv("TWINCELL_TUNE_SLEEP", "0.7")
    config = TuneConfig(tasks=("pick_place", "cube_push"), trials=9, steps=20_000, short_steps=5_000)
    storage = tmp_path / "ray.journal"
    summary = tune_ray(config, ray_head, storage, trial_fn=synthetic_trial, timeout_s=240)
    trials = summary["trials"]
    assert [r["number"] for r in trials] == list(range(9))
    design = initial_design(config.space, 7, config.seed)
    assert [r["params"] for r in trials[:7]] == design  # the initial design is evaluated first
    crashed = trials[4]
    assert crashed["state"] == "FAIL" and "synthetic crash in iteration 4" in crashed["error"]
    done = [r for r in trials if r["state"] == "COMPLETE"]
    assert len(done) == 8
    assert {r["fidelity"] for r in done} <= {"short", "full"} and any(r["fidelity"] == "full" for r in done)
    assert summary["best"]["fidelity"] == "full"
    # each trial's result is a function of its parameters and iteration: replay reproduces it serially
    for k in (0, 8):
        result = replay_trial(storage, k, trial_fn=synthetic_trial, out_dir=tmp_path / f"replay{k}")
        assert result["match"], result["differences"]
    # and the trials ran two at a time
    spans = sorted((r["started"], r["ended"]) for r in _ray_spans(storage))
    assert len(spans) == 8
    assert any(b0 < a1 for (a0, a1), (b0, b1) in zip(spans, spans[1:])), spans


def _ray_spans(storage: Path) -> list[dict]:
    """Start and end of each trial from Ray's own result files (Ray's wall clock, not the tuner's)."""
    import json

    spans = []
    for result in Path(str(storage) + ".ray").glob("study/*/result.json"):
        rows = [json.loads(line) for line in result.read_text().splitlines() if line.strip()]
        if rows:
            first, last = rows[0], rows[-1]
            spans.append({"started": first["timestamp"] - first["time_this_iter_s"], "ended": last["timestamp"]})
    return spans


def test_ray_refuses_a_storage_that_already_holds_trials(ray_head, tmp_path):
    from learn.tune import tune
    from learn.tune_ray import tune_ray
    from twincell.errors import TwincellError

    config = TuneConfig(tasks=("pick_place",), trials=1, steps=20_000)
    tune(config, tmp_path / "s.journal", trial_fn=synthetic_trial)
    with pytest.raises(TwincellError, match="already holds 1 trials"):
        tune_ray(config, ray_head, tmp_path / "s.journal", trial_fn=synthetic_trial)
