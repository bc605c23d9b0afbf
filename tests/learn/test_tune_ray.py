"""``--ray``: the study's trials on a real Ray head (2 CPUs, loopback), with the synthetic trial function.

The head is a ``ray start --head --block`` process in its own session, started and stopped by this
module (SIGTERM to its process group, SIGKILL if it has not gone in 5 s, then any process whose command
line names the head's temporary folder), so nothing outlives the test.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from learn.tune import TuneConfig, initial_design, replay_trial
from learn.tune_testing import synthetic_trial

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head():
    pytest.importorskip("ray.tune")
    import ray

    port = _free_port()
    temp = tempfile.mkdtemp(prefix="rayt", dir="/tmp")  # short: Ray's socket paths must fit 107 characters
    ray_bin = Path(sys.executable).parent / "ray"
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    log = open(Path(temp) / "head.log", "w")
    head = subprocess.Popen([str(ray_bin), "start", "--head", "--block", "--num-cpus", "2", "--node-ip-address",
                             "127.0.0.1", "--port", str(port), "--include-dashboard", "false", "--temp-dir", temp,
                             "--disable-usage-stats"], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                ray.init(address=address, log_to_driver=False)
                cpus = ray.cluster_resources().get("CPU")
                ray.shutdown()
                break
            except Exception:
                if head.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"the Ray head did not start: {(Path(temp) / 'head.log').read_text()[-2000:]}")
                time.sleep(0.5)
        assert cpus == 2
        yield address
    finally:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(10)
        log.close()
        for pid in _pids_using(temp):  # anything of this head's that left its process group
            os.kill(pid, signal.SIGKILL)


def _pids_using(temp: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if temp in (entry / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(entry.name))
            except OSError:
                pass
    return pids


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
