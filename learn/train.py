"""Training with stable-baselines3: PPO with the paper's settings (batch 512, buffer 10,240, learning
rate 3e-4 on a linear schedule, γ = 0.95) or SAC, on vectorised twin environments (one process per
core). The budget counts cell steps, geometry steps included. Writes into the run folder: the final
policy, checkpoints, ``learning_curve.csv`` and ``learning_curve.png``, and ``train.json``.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from learn.envs import EnvConfig, TwinCellEnv
from learn.fidelity import CellFidelity
from twincell.errors import ConfigError, UnknownNameError

__all__ = ["TrainConfig", "train", "PPO_PAPER"]

ALGOS = ("ppo", "sac", "sac-per")  # sac-per: SAC with prioritized replay (learn.prioritized, "Improved SAC")
BACKENDS = ("kinematic", "twin")
PPO_PAPER = {"batch_size": 512, "buffer_size": 10_240, "learning_rate": 3e-4, "gamma": 0.95}


@dataclass(frozen=True)
class TrainConfig:
    env: EnvConfig = field(default_factory=EnvConfig)
    algo: str = "ppo"
    steps: int = 1_000_000  # cell steps
    seed: int = 0
    backend: str = "kinematic"  # the vectorised kinematic cell, or the SAPIEN twin (one process per env)
    n_envs: int = 64
    checkpoint_every: int = 200_000
    net_arch: tuple[int, ...] = (64, 64)
    init: str | None = None  # a policy file to start from (PPO): actor, critic and action noise
    shards: int = 1  # kinematic backend: processes the cells are split over (2 uses both cores)
    fidelity: CellFidelity = field(default_factory=CellFidelity)  # kinematic backend: how closely it follows the twin
    # The hyper-parameters a baseline's sweep tunes (None: the paper's PPO settings, SAC's below): the initial
    # learning rate (PPO's decays linearly to 0), the entropy coefficient (PPO: 0; SAC: "auto", tuned to a target
    # entropy) and PPO's rollout, in transitions over all environments (the paper's buffer of 10,240).
    learning_rate: float | None = None
    ent_coef: float | None = None
    rollout: int | None = None

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise UnknownNameError("algorithm", self.algo, ALGOS)
        if self.backend not in BACKENDS:
            raise UnknownNameError("backend", self.backend, BACKENDS)
        if self.steps < 1000:
            raise ConfigError(f"--steps must be at least 1,000 cell steps, got {self.steps}")
        if self.n_envs < 1:
            raise ConfigError(f"n_envs must be at least 1, got {self.n_envs}")
        rollout = self.rollout or PPO_PAPER["buffer_size"]
        if self.algo == "ppo" and (rollout % self.n_envs or rollout < PPO_PAPER["batch_size"]):
            raise ConfigError(f"n_envs ({self.n_envs}) must divide PPO's rollout of {rollout} transitions, and the rollout "
                              f"must hold at least one batch ({PPO_PAPER['batch_size']})")
        if self.learning_rate is not None and not 0 < self.learning_rate < 1:
            raise ConfigError(f"--learning-rate must lie in (0, 1), got {self.learning_rate}")
        if self.fidelity.header() and self.backend != "kinematic":
            raise ConfigError(f"{' '.join(self.fidelity.flags())} set the kinematic cell's fidelity to the twin: "
                              "leave them out with --backend twin")
        if self.ent_coef is not None and not 0 <= self.ent_coef < 1:
            raise ConfigError(f"--ent-coef must lie in [0, 1), got {self.ent_coef}")


def _make_env(config: EnvConfig, rank: int, seed: int):
    def thunk():
        import torch

        torch.set_num_threads(1)
        env = TwinCellEnv(config)
        env.reset(seed=seed + 1000 * rank)
        return env

    return thunk


class _Recorder:
    """Counts cell steps, records finished episodes, writes the learning curve, saves checkpoints."""

    def __init__(self, out: Path, budget: int, checkpoint_every: int, meta: dict, progress: bool) -> None:
        from tqdm import tqdm

        self.out, self.budget, self.every, self.meta = out, budget, checkpoint_every, meta
        self.cell_steps = self.agent_steps = 0
        self.next_checkpoint = checkpoint_every
        self.episodes: list[tuple[bool, bool, bool, float]] = []
        self.returns = np.zeros(0)
        self.rows: list[dict] = []
        self.start = time.perf_counter()
        self.bar = tqdm(total=budget, desc=f"train {meta['task']}", unit="step", unit_scale=True, disable=not progress)

    def on_step(self, infos, rewards, dones, model) -> bool:
        if len(self.returns) != len(infos):
            self.returns = np.zeros(len(infos))
        n = sum(int(i.get("step_cell_steps", 1)) for i in infos)
        self.cell_steps += n
        self.agent_steps += len(infos)
        self.bar.update(n)
        self.returns += rewards
        for k, (info, done) in enumerate(zip(infos, dones)):
            if done:
                self.episodes.append((bool(info["success"]), bool(info["collision"]), bool(info["overtime"]),
                                      float(self.returns[k])))
                self.returns[k] = 0.0
        if self.cell_steps >= self.next_checkpoint:
            self.save(model, self.out / "checkpoints" / f"cell_{self.cell_steps:08d}.policy")
            self.next_checkpoint += self.every
        return self.cell_steps < self.budget

    def on_rollout_end(self) -> None:
        recent = self.episodes[-100:]
        if not recent:
            return
        arr = np.array(recent, dtype=float)
        row = {"cell_steps": self.cell_steps, "agent_steps": self.agent_steps, "episodes": len(self.episodes),
               "success_rate": arr[:, 0].mean(), "collision_rate": arr[:, 1].mean(), "overtime_rate": arr[:, 2].mean(),
               "mean_return": arr[:, 3].mean(), "wall_s": time.perf_counter() - self.start}
        self.rows.append(row)
        path = self.out / "learning_curve.csv"
        with open(path, "a", newline="") as f:  # appended as it goes, so a long run can be watched
            writer = csv.DictWriter(f, fieldnames=list(row))
            if len(self.rows) == 1:
                writer.writeheader()
            writer.writerow(row)
        self.bar.set_postfix(success=f"{row['success_rate']:.2f}", collide=f"{row['collision_rate']:.2f}")

    def save(self, model, path: Path) -> Path:
        """A policy file of the model as it is now (PPO's Gaussian actor, or SAC's squashed one)."""
        from learn.policy import save_actor

        meta = {**self.meta, "cell_steps": self.cell_steps}
        return save_actor(model.policy, path, meta) if hasattr(model.policy, "mlp_extractor") else \
            _save_sac(model, path, meta)

    def write_curve(self) -> None:
        if not self.rows:
            return
        plot_learning_curves({self.meta["label"]: self.rows}, self.out / "learning_curve.png")


def plot_learning_curves(curves: dict[str, list[dict]], path: Path) -> Path:
    """Success rate (last 100 episodes) against cell steps, one line per run (the paper's Fig. 9)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    colours = matplotlib.colormaps["tab20"].colors
    for k, (label, rows) in enumerate(curves.items()):
        x = [r["cell_steps"] for r in rows]
        style = {"label": label, "color": colours[k % len(colours)], "linestyle": "--" if "pure" in label else "-"}
        axes[0].plot(x, [r["success_rate"] for r in rows], **style)
        axes[1].plot(x, [r["mean_return"] for r in rows], **style)
    axes[0].set_ylabel("success rate (last 100 episodes)")
    axes[1].set_ylabel("mean episode return")
    for ax in axes:
        ax.set_xlabel("cell steps")
        ax.grid(alpha=0.3)
    axes[0].set_ylim(0, 1.02)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def train(config: TrainConfig, out: str | Path, progress: bool = True, command: str | None = None) -> dict:
    """Train, save ``policy.policy`` and the learning curve under ``out``; returns the run summary."""
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "learning_curve.csv").unlink(missing_ok=True)
    torch.manual_seed(config.seed)
    torch.set_num_threads(1)
    if config.backend == "kinematic":
        from learn.fast_env import FastVecEnv, ShardedVecEnv

        fidelity = config.fidelity
        vec = (ShardedVecEnv(config.env, config.n_envs, config.shards, seed=config.seed, fidelity=fidelity)
               if config.shards > 1 else FastVecEnv(config.env, config.n_envs, seed=config.seed, fidelity=fidelity))
    else:
        env_fns = [_make_env(config.env, rank, config.seed) for rank in range(config.n_envs)]
        vec = SubprocVecEnv(env_fns) if config.n_envs > 1 else DummyVecEnv(env_fns)
        vec.seed(config.seed)
    label = f"{config.env.planner.mode} {config.algo.upper()}"
    hyper = {k: getattr(config, k) for k in ("learning_rate", "ent_coef", "rollout") if getattr(config, k) is not None}
    hyper.update(config.fidelity.header())  # only where set, so a default run's file is as it always was
    meta = {"task": config.env.task, "algo": config.algo, "mode": config.env.planner.mode, "label": label,
            "env": config.env.to_dict(), "seed": config.seed, "backend": config.backend, **hyper}
    recorder = _Recorder(out, config.steps, config.checkpoint_every, meta, progress)

    class Hook(BaseCallback):
        def _on_step(self) -> bool:
            return recorder.on_step(self.locals["infos"], self.locals["rewards"], self.locals["dones"], self.model)

        def _on_rollout_end(self) -> None:
            recorder.on_rollout_end()

    policy_kwargs = {"net_arch": list(config.net_arch)}
    if config.algo == "ppo":
        lr0 = config.learning_rate or PPO_PAPER["learning_rate"]
        model = PPO("MlpPolicy", vec, n_steps=(config.rollout or PPO_PAPER["buffer_size"]) // config.n_envs,
                    batch_size=PPO_PAPER["batch_size"], learning_rate=lambda progress_left: lr0 * progress_left,
                    gamma=PPO_PAPER["gamma"], ent_coef=config.ent_coef or 0.0, seed=config.seed, device="cpu",
                    policy_kwargs={**policy_kwargs, "log_std_init": -1.0})
    else:
        from learn.prioritized import PrioritizedSAC

        model = (SAC if config.algo == "sac" else PrioritizedSAC)(
            "MlpPolicy", vec, learning_rate=config.learning_rate or 3e-4, buffer_size=300_000, batch_size=256,
            gamma=0.95, learning_starts=2_000, train_freq=1, gradient_steps=1,
            ent_coef="auto" if config.ent_coef is None else config.ent_coef, seed=config.seed, device="cpu",
            policy_kwargs=policy_kwargs)
    started_from = {}
    if config.init is not None:
        if config.algo != "ppo":
            raise ConfigError("--init seeds PPO only")
        from learn.policy import file_sha256, load_policy, warm_start

        warm_start(model.policy, load_policy(config.init, config.env.task))
        started_from = {"init_sha256": file_sha256(config.init)}  # which file it was: a path's file may be replaced
    start = time.perf_counter()
    try:
        model.learn(total_timesteps=config.steps, callback=Hook())
    finally:
        vec.close()
        recorder.bar.close()
    wall = time.perf_counter() - start
    policy_path = out / "policy.policy"
    recorder.save(model, policy_path)
    recorder.write_curve()
    summary = {"policy": str(policy_path), "task": config.env.task, "algo": config.algo, "mode": config.env.planner.mode,
               "cell_steps": recorder.cell_steps, "agent_steps": recorder.agent_steps,
               "episodes": len(recorder.episodes), "wall_clock_s": round(wall, 1), "seed": config.seed,
               "command": command or " ".join(sys.argv), "env": config.env.to_dict(), **hyper, **started_from}
    (out / "train.json").write_text(json.dumps(summary, indent=2))
    return summary


def _save_sac(model, path: Path, meta: dict) -> Path:
    """SAC's actor (latent_pi + mu) in the same file format as PPO's."""
    import torch
    from torch import nn

    from planning.control import ACT_DIM, OBS_DIM
    from learn.policy import POLICY_FORMAT, Actor, write_policy

    linears = [m for m in model.actor.latent_pi if isinstance(m, nn.Linear)]
    hidden = [m.out_features for m in linears]
    actor = Actor(OBS_DIM, ACT_DIM, hidden, "relu")
    with torch.no_grad():
        for s, d in zip(linears, [m for m in actor.latent if isinstance(m, nn.Linear)]):
            d.weight.copy_(s.weight), d.bias.copy_(s.bias)
        actor.mean.weight.copy_(model.actor.mu.weight), actor.mean.bias.copy_(model.actor.mu.bias)
    header = {"format": POLICY_FORMAT, "obs_dim": OBS_DIM, "act_dim": ACT_DIM, "hidden": hidden,
              "activation": "relu", "squash": True, **meta}
    return write_policy(path, header, {"actor": actor.state_dict()})
