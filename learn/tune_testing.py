"""A synthetic trial function for testing the tuner without training (like ``optuna.testing``).

``synthetic_trial`` maps (D_T, D_F, D_S) to rates with a known optimum near the paper's (0.29, 0.18,
0.037); more training steps and a promoted ("full") stage lower the failure rates, so multi-fidelity
behaves as it does with real training. It is deterministic in (params, seed, steps). Environment
variables make it misbehave on purpose, for the crash and kill tests (they cross into Ray workers and
subprocesses): ``TWINCELL_TUNE_CRASH_AT=K`` raises in iteration K, ``TWINCELL_TUNE_KILL_AT=K`` sends
SIGKILL to its own process in iteration K, ``TWINCELL_TUNE_SLEEP=S`` makes every stage take S seconds
(so that parallel trials overlap in time).
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np

OPTIMUM = {"D_T": 0.29, "D_F": 0.18, "D_S": 0.037}
SCALE = {"D_T": 0.3, "D_F": 0.3, "D_S": 0.03}


def synthetic_metrics(params: dict, seed: int, steps: int) -> dict:
    distance = sum(((params[n] - OPTIMUM[n]) / SCALE[n]) ** 2 for n in OPTIMUM)
    training = 1.0 / (1.0 + steps / 10_000)  # less training, more failures
    noise = np.random.default_rng(seed).normal(0, 0.002)
    collision = float(np.clip(0.6 * distance * (1 + training) + 0.01 * training + noise, 0, 0.5))
    overtime = float(np.clip(0.4 * distance + 0.02 * training, 0, 0.4))
    return {"episodes": 200, "success_rate": 1 - collision - overtime, "overtime_rate": overtime,
            "collision_rate": collision, "mean_steps": 300.0}


def synthetic_trial(spec) -> dict:
    crash = os.environ.get("TWINCELL_TUNE_CRASH_AT")
    if crash is not None and spec.iteration == int(crash):
        raise RuntimeError(f"synthetic crash in iteration {spec.iteration}")
    kill = os.environ.get("TWINCELL_TUNE_KILL_AT")
    if kill is not None and spec.iteration == int(kill):
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(float(os.environ.get("TWINCELL_TUNE_SLEEP", "0")))
    steps = spec.steps + (sum(1 for _ in spec.init) and 10_000)  # a continued stage has trained more
    tasks = {t: synthetic_metrics(spec.params, spec.seed + i, steps) for i, t in enumerate(spec.tasks)}
    return {"tasks": tasks, "policies": {t: f"{spec.out_dir}/{t}.policy" for t in spec.tasks},
            "train_steps": spec.steps * len(spec.tasks), "eval_steps": 0, "wall_s": 0.0}
