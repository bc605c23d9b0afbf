"""Evaluation with the paper's metrics (Table 2): success rate ± standard error, mean completion steps
of the successful episodes ± standard error, collision and overtime rates.

Evaluation cell seeds start at ``TRAIN_SEED_LIMIT``, so they never overlap the training seeds.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from learn.envs import TRAIN_SEED_LIMIT, EnvConfig, TwinCellEnv
from learn.episodes import EpisodeOutcome, summarize
from twincell.errors import ConfigError

__all__ = ["eval_seeds", "run_policy_episode", "evaluate"]


def eval_seeds(seed: int, episodes: int) -> list[int]:
    return [TRAIN_SEED_LIMIT + seed * 100_000 + i for i in range(episodes)]


def run_policy_episode(env: TwinCellEnv, policy, cell_seed: int, stochastic: bool = True) -> EpisodeOutcome:
    """One whole episode: the geometry planner while D_ro is above the switch distance (adaptive) and
    the policy otherwise; the policy's action noise comes from a generator seeded by the episode."""
    import numpy as np

    rng = np.random.default_rng(cell_seed) if stochastic else None
    obs, info = env.reset(options={"cell_seed": cell_seed})
    done = info["done_before_rl"]
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs, rng))
        done = terminated or truncated
    return EpisodeOutcome(task=env.config.task, seed=cell_seed, steps=info["episode_steps"], success=info["success"],
                          collision=info["collision"], overtime=info["overtime"], ik_failures=info["ik_failures"])


def _worker(args: tuple[dict, str | None, list[int]]) -> list[EpisodeOutcome]:
    import torch

    from learn.policy import load_policy

    torch.set_num_threads(1)
    config, policy_path, seeds = args
    env_config = EnvConfig.from_dict(config)
    policy = load_policy(policy_path, env_config.task)
    env = TwinCellEnv(env_config)
    return [run_policy_episode(env, policy, s) for s in seeds]


def evaluate(policy_path: str | Path, config: EnvConfig, episodes: int = 200, seed: int = 0, workers: int = 2,
             progress: bool = True) -> dict:
    """Run ``episodes`` fresh-seed episodes in ``workers`` processes and summarise them like Table 2."""
    seeds = eval_seeds(seed, episodes)
    chunks = [seeds[i:i + 10] for i in range(0, len(seeds), 10)]
    jobs = [(config.to_dict(), str(policy_path), chunk) for chunk in chunks]
    outcomes: list[EpisodeOutcome] = []
    bar = tqdm(total=episodes, desc=f"eval {config.task}", unit="ep", disable=not progress, leave=False)
    if workers <= 1:
        for job in jobs:
            outcomes += _worker(job)
            bar.update(len(job[2]))
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            for result in pool.map(_worker, jobs):
                outcomes += result
                bar.update(len(result))
    bar.close()
    summary = summarize(outcomes)
    return {"task": config.task, **summary}


def evaluate_kinematic(policy_path: str | Path, config: EnvConfig, episodes: int = 200, seed: int = 0,
                       stochastic: bool = True, fidelity=None) -> dict:
    """The same episodes (same cell seeds) in the kinematic training cell, all at once: how far the
    twin's result is from what the policy was trained to do, and which links the collisions hit. ``fidelity``: the
    cell's ``CellFidelity`` (default: the one the shipped recipes train in)."""
    from collections import Counter

    import numpy as np

    from learn.kinematic_cell import CellFidelity, KinematicCell
    from learn.policy import load_policy
    from planning.adaptive import DroHistory, drives_geometry, switch_distance, zone_floor_at
    from planning.control import GeometryController, observation_batch, rl_goal_batch
    from planning.stages import Stage

    if config.action != "step":
        raise ConfigError(f"the kinematic evaluation runs step actions only, not {config.action!r}: evaluate a waypoint "
                          "policy in the twin (`twincell eval`)")
    policy = load_policy(policy_path, config.task)
    seeds = np.array(eval_seeds(seed, episodes))
    spec, p = config.spec, config.planner
    cell = KinematicCell(spec.task, episodes, obstacle=spec.obstacle, motion=spec.motion,
                         distance_noise=spec.distance_noise, fidelity=fidelity or CellFidelity())
    cell.rng = np.random.default_rng(seed)
    cell.reset(np.ones(episodes, bool), seeds)
    controllers = [GeometryController(config.task, p.d_s) for _ in range(episodes)]
    done = np.zeros(episodes, bool)
    outcomes: list[EpisodeOutcome | None] = [None] * episodes
    rng = np.random.default_rng(seed)
    std = np.asarray(policy.meta.get("action_std", np.zeros(7))) if stochastic else np.zeros(7)
    s = cell.observe()
    d_ro = DroHistory(episodes)
    d_ro.push(s.d_ro)
    while not done.all():
        obs = observation_batch(s.tcp_pose, s.grasp_pose, s.obstacle_pose, s.goal_position, s.d_ro, s.d_gt, s.d_gp)
        action = policy.means(obs) + std * rng.normal(size=(len(obs), 7))
        action = np.clip(action, -1, 1)
        goal, grip = rl_goal_batch(s.tcp_pose, action, p.d_s, cell.grasp_task & (s.stage == Stage.EXECUTING), s.d_gt,
                                   floor=p.mode != "pure")
        d_switch = switch_distance(p.d_t, s.stage, s.d_gt, s.d_gp,
                                   zone_floor_at(s.tcp_pose[:, 2, 3], p.zone_floor, p.d_f), p.task_zone, d_ro.closing())
        geometry = drives_geometry(p.mode, s.d_ro, d_switch)
        for i in np.flatnonzero(geometry & ~done):
            goal[i], grip[i], _ = controllers[i].command_from(s.tcp_pose[i], s.grasp_pose[i], s.goal_position[i],
                                                              s.stage[i])
        cell.step(~done, goal, grip)
        s = cell.observe(~done)
        d_ro.push(s.d_ro, ~done)
        finished = ~done & (s.success | s.collided | (s.step >= spec.max_steps))
        for i in np.flatnonzero(finished):
            outcomes[i] = EpisodeOutcome(task=config.task, seed=int(seeds[i]), steps=int(s.step[i]),
                                         success=bool(s.success[i]), collision=bool(s.collided[i] and not s.success[i]),
                                         overtime=bool(not (s.success[i] or s.collided[i])))
        done |= finished
    # Where the arm was hit: the links of each collision (an episode may count several), the first thing to look at
    # when the twin and this cell disagree or a scenario's collisions stay high.
    links = Counter(link for i, o in enumerate(outcomes) if o.collision for link in cell.collided_links[i])
    return {"task": config.task, **summarize(outcomes), "cell_steps": int(sum(o.steps for o in outcomes)),
            "collision_links": dict(sorted(links.items()))}
