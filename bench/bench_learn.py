"""Benchmark learning: environment steps per second on one core (the vectorised kinematic cell, and
the SAPIEN twin's Gymnasium env for comparison) and PPO training steps per second.

Usage: ``python bench/bench_learn.py [--json] [--seconds S]``. Goal (issue 3): >= 10,000 env steps/s on
one core for the state-based environment.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from learn.envs import EnvConfig, TwinCellEnv  # noqa: E402
from learn.fast_env import FastVecEnv  # noqa: E402
from twincell.spec import PlannerParams  # noqa: E402


def kinematic_steps_per_second(mode: str, num_envs: int, seconds: float) -> float:
    env = FastVecEnv(EnvConfig(planner=PlannerParams(mode=mode)), num_envs, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    cells, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, _, infos = env.step(rng.uniform(-1, 1, (num_envs, 7)))
        cells += sum(i["step_cell_steps"] for i in infos)
    return cells / (time.perf_counter() - start)


def twin_steps_per_second(seconds: float) -> float:
    env = TwinCellEnv(EnvConfig(planner=PlannerParams(mode="pure")))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    cells, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 7))
        cells += info["step_cell_steps"]
        if terminated or truncated:
            env.reset()
    return cells / (time.perf_counter() - start)


def ppo_steps_per_second(steps: int) -> float:
    import torch

    from learn.train import TrainConfig, train

    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as out:
        summary = train(TrainConfig(env=EnvConfig(), steps=steps, seed=0), out, progress=False)
    return summary["cell_steps"] / summary["wall_clock_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--ppo-steps", type=int, default=60_000)
    args = parser.parse_args()
    out = {
        "kinematic_pure_steps_per_s_1core": kinematic_steps_per_second("pure", 256, args.seconds),
        "kinematic_adaptive_steps_per_s_1core": kinematic_steps_per_second("adaptive", 256, args.seconds),
        "twin_env_steps_per_s_1core": twin_steps_per_second(args.seconds),
        "ppo_cell_steps_per_s": ppo_steps_per_second(args.ppo_steps),
    }
    if args.json:
        print(json.dumps(out))
        return
    print(f"kinematic cell, pure mode (policy every step), 1 core: {out['kinematic_pure_steps_per_s_1core']:>9,.0f} steps/s  (goal >= 10,000)")
    print(f"kinematic cell, adaptive mode, 1 core:                 {out['kinematic_adaptive_steps_per_s_1core']:>9,.0f} steps/s")
    print(f"SAPIEN twin env, pure mode, 1 core:                    {out['twin_env_steps_per_s_1core']:>9,.0f} steps/s")
    print(f"PPO training (kinematic cell, paper settings):         {out['ppo_cell_steps_per_s']:>9,.0f} cell steps/s")


if __name__ == "__main__":
    main()
