"""The state-based training environment: N kinematic cells as one stable-baselines3 VecEnv.

Same observation (Eq. 5), action (Eq. 6), reward (Eqs. 9-16), adaptive switch and semi-MDP as
``learn.envs.TwinCellEnv``, over ``learn.kinematic_cell.KinematicCell`` instead of SAPIEN, so that a
million cell steps of training fit in minutes on two cores. Policies trained here are evaluated in
the SAPIEN twin.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from learn.envs import TRAIN_SEED_LIMIT, EnvConfig
from learn.kinematic_cell import BatchState, CellFidelity, KinematicCell
from learn.reward import reward_terms
from planning.adaptive import DroHistory, drives_geometry, switch_distance, zone_floor_at
from planning.control import (ACT_DIM, OBS_DIM, WAYPOINT_REACH, WAYPOINT_STEPS, GeometryController, observation_batch,
                              rl_goal_batch, toward_batch)
from planning.stages import Stage, step_events
from twincell.errors import ConfigError

__all__ = ["FastVecEnv", "ShardedVecEnv"]


class _WholeVecEnv(VecEnv):
    """A VecEnv with no sub-environment objects: attributes belong to the whole, and there are no
    per-environment methods or wrappers."""

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        raise AttributeError(f"{type(self).__name__} has no per-environment method {method_name!r}")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._get_indices(indices))


class FastVecEnv(_WholeVecEnv):
    """``num_envs`` kinematic cells; each agent step runs the policy's cell step and then the geometry
    planner's steps until D_ro is at or below the switch distance again (adaptive mode), counting every
    cell step. ``fidelity``: how closely the cells follow the twin (``CellFidelity``)."""

    def __init__(self, config: EnvConfig, num_envs: int = 16, seed: int = 0,
                 fidelity: CellFidelity = CellFidelity()) -> None:
        self.config = config
        self.render_mode = None
        spec = config.spec
        self.cell = KinematicCell(spec.task, num_envs, obstacle=spec.obstacle, motion=spec.motion,
                                  distance_noise=spec.distance_noise, fidelity=fidelity)
        self.cell.rng = np.random.default_rng(seed + 7919)
        super().__init__(num_envs, spaces.Box(-5.0, 5.0, (OBS_DIM,), np.float32),
                         spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32))
        self._episode_seeds = np.random.default_rng(seed)
        self.controllers = [GeometryController(config.task, config.planner.d_s) for _ in range(num_envs)]
        self.d_ro = DroHistory(num_envs)
        self.returns = np.zeros(num_envs)
        self.cell_steps = np.zeros(num_envs, int)
        self.skipped_episodes = 0
        self._actions: np.ndarray | None = None

    # -- cell steps ----------------------------------------------------------------------------
    def _advance(self, rows: np.ndarray, goal: np.ndarray, gripper_open: np.ndarray, before: BatchState,
                 reward: np.ndarray) -> BatchState:
        self.cell.step(rows, goal, gripper_open)
        after = self.cell.observe(rows)
        self.d_ro.push(after.d_ro, rows)
        events = step_events(before.stage, after.stage, after.success, after.collided, before.collided)
        r = reward_terms(after.stage, after.d_gt, after.d_gp, after.d_ro, events, self.config.planner.d_f,
                         self.config.reward).total
        reward += np.where(rows, r, 0.0)
        self.cell_steps += rows
        return after

    def _finished(self, state: BatchState) -> np.ndarray:
        return state.success | state.collided | (state.step >= self.config.spec.max_steps)

    def _geometry(self, rows: np.ndarray, state: BatchState, reward: np.ndarray) -> BatchState:
        """Geometry steps for ``rows`` while D_ro is above the switch distance (none in pure mode: there
        the policy acts on every step)."""
        if self.config.planner.mode == "pure":
            return state
        while True:
            p = self.config.planner
            d_switch = switch_distance(p.d_t, state.stage, state.d_gt, state.d_gp,
                                       zone_floor_at(state.tcp_pose[:, 2, 3], p.zone_floor, p.d_f), p.task_zone,
                                       self.d_ro.closing())
            geo = rows & ~self._finished(state) & drives_geometry(p.mode, state.d_ro, d_switch)
            if not geo.any():
                return state
            goal = np.repeat(np.eye(4)[None], self.num_envs, axis=0)
            grip = np.ones(self.num_envs, bool)
            for i in np.flatnonzero(geo):
                goal[i], grip[i], _ = self.controllers[i].command_from(
                    state.tcp_pose[i], state.grasp_pose[i], state.goal_position[i], state.stage[i])
            state = self._advance(geo, goal, grip, state, reward)

    def _to_waypoint(self, before: BatchState, holding: np.ndarray, floor: bool, reward: np.ndarray) -> BatchState:
        """``TwinCellEnv._to_waypoint`` for every cell: at least one cell step each, at most ``WAYPOINT_STEPS``."""
        waypoint, grip = rl_goal_batch(before.tcp_pose, self._actions, WAYPOINT_REACH, holding, before.d_gt, floor=floor)
        state, active = before, np.ones(self.num_envs, bool)
        for k in range(WAYPOINT_STEPS):
            goal, there = toward_batch(state.tcp_pose, waypoint, self.config.planner.d_s)
            if k:
                active &= ~there & ~self._finished(state)
            if not active.any():
                break
            state = self._advance(active, goal, grip, state, reward)
        return state

    def _start(self, rows: np.ndarray) -> BatchState:
        """New episodes in ``rows``, rolled by the geometry planner to the policy's first decision;
        episodes that end before the policy is ever asked are replaced (nothing to learn from them)."""
        state = self.cell.observe()
        while rows.any():
            seeds = self._episode_seeds.integers(TRAIN_SEED_LIMIT, size=int(rows.sum()))
            self.cell.reset(rows, seeds)
            for i in np.flatnonzero(rows):
                self.controllers[i] = GeometryController(self.config.task, self.config.planner.d_s)
            self.returns[rows] = 0.0
            self.cell_steps[rows] = 0
            state = self.cell.observe(rows)
            self.d_ro.reset(rows)
            self.d_ro.push(state.d_ro, rows)
            state = self._geometry(rows, state, np.zeros(self.num_envs))
            rows = rows & self._finished(state)
            self.skipped_episodes += int(rows.sum())
        return state

    def _obs(self, s: BatchState) -> np.ndarray:
        return observation_batch(s.tcp_pose, s.grasp_pose, s.obstacle_pose, s.goal_position, s.d_ro, s.d_gt, s.d_gp)

    # -- VecEnv API ------------------------------------------------------------------------------
    def reset(self):
        seeds = [s for s in self._seeds if s is not None] if self._seeds else []
        if seeds:
            self._episode_seeds = np.random.default_rng(seeds[0])
        self._reset_seeds()
        return self._obs(self._start(np.ones(self.num_envs, bool)))

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        before = self.cell.observe()
        reward = np.zeros(self.num_envs)
        steps_before = self.cell_steps.copy()
        everyone = np.ones(self.num_envs, bool)
        holding, floor = self.cell.grasp_task & (before.stage == Stage.EXECUTING), self.config.planner.mode != "pure"
        if self.config.action == "waypoint":
            state = self._to_waypoint(before, holding, floor, reward)
        else:
            goal, grip = rl_goal_batch(before.tcp_pose, self._actions, self.config.planner.d_s, holding, before.d_gt,
                                       floor=floor)
            state = self._advance(everyone, goal, grip, before, reward)
        state = self._geometry(everyone, state, reward)
        self.returns += reward
        done = self._finished(state)
        infos = [{"step_cell_steps": int(self.cell_steps[i] - steps_before[i])} for i in range(self.num_envs)]
        obs = self._obs(state)
        if done.any():
            for i in np.flatnonzero(done):
                infos[i].update({
                    "terminal_observation": obs[i], "success": bool(state.success[i]),
                    "collision": bool(state.collided[i] and not state.success[i]),
                    "overtime": bool(not (state.success[i] or state.collided[i])),
                    "TimeLimit.truncated": bool(not (state.success[i] or state.collided[i])),
                    "episode": {"r": float(self.returns[i]), "l": int(self.cell_steps[i])},
                })
            state = self._start(done)
            obs = self._obs(state)
        return obs, reward.astype(np.float32), done, infos

    def close(self) -> None:
        pass


def _shard_worker(remote, config_dict: dict, num_envs: int, seed: int, fidelity: CellFidelity) -> None:
    import torch

    torch.set_num_threads(1)
    env = FastVecEnv(EnvConfig.from_dict(config_dict), num_envs, seed=seed, fidelity=fidelity)
    while True:
        cmd, data = remote.recv()
        if cmd == "reset":
            remote.send(env.reset())
        elif cmd == "step":
            env.step_async(data)
            remote.send(env.step_wait())
        else:
            remote.close()
            return


class ShardedVecEnv(_WholeVecEnv):
    """Several ``FastVecEnv`` shards in worker processes behind one VecEnv, so that training steps the
    kinematic cells on every core. Shard k is seeded ``seed + 1000 k``."""

    def __init__(self, config: EnvConfig, num_envs: int = 64, shards: int = 2, seed: int = 0,
                 fidelity: CellFidelity = CellFidelity()) -> None:
        import multiprocessing as mp

        if num_envs % shards:
            raise ConfigError(f"--n-envs ({num_envs}) must be a multiple of --shards ({shards}), e.g. --n-envs "
                              f"{max(shards, num_envs // shards * shards)}")
        self.config, self.render_mode, self._per = config, None, num_envs // shards
        ctx = mp.get_context("forkserver")
        self._remotes, self._procs = [], []
        for k in range(shards):
            local, remote = ctx.Pipe()
            proc = ctx.Process(target=_shard_worker, daemon=True,
                               args=(remote, config.to_dict(), self._per, seed + 1000 * k, fidelity))
            proc.start()
            remote.close()
            self._remotes.append(local)
            self._procs.append(proc)
        super().__init__(num_envs, spaces.Box(-5.0, 5.0, (OBS_DIM,), np.float32),
                         spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32))

    def reset(self):
        for r in self._remotes:
            r.send(("reset", None))
        self._reset_seeds()
        return np.concatenate([r.recv() for r in self._remotes])

    def step_async(self, actions: np.ndarray) -> None:
        for k, r in enumerate(self._remotes):
            r.send(("step", np.asarray(actions)[k * self._per:(k + 1) * self._per]))

    def step_wait(self):
        results = [r.recv() for r in self._remotes]
        obs, rewards, dones, infos = zip(*results)
        return np.concatenate(obs), np.concatenate(rewards), np.concatenate(dones), [i for part in infos for i in part]

    def close(self) -> None:
        for r, p in zip(self._remotes, self._procs):
            try:
                r.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
            p.join(timeout=5)
