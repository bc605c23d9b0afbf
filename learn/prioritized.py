"""SAC with prioritized experience replay (Schaul et al., 2016), the paper's "Improved SAC" baseline after Chen et
al. [24]: transitions are replayed with probability p_i^α / Σ p^α, p_i = |δ_i| + ε the latest TD error of
transition i, and each sample's critic loss is weighted by (N·P(i))^-β / max w (the bias correction), β annealed
linearly from β0 to 1 over the training budget. stable-baselines3 has no prioritized buffer; this is one over its
``ReplayBuffer``, with a sum tree for O(log N) sampling and updates, and the SAC update with the weights in the
critic's loss.

Deterministic: sampling draws from the buffer's own generator, seeded by the model's seed.
"""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import polyak_update

__all__ = ["SumTree", "PrioritizedReplayBuffer", "PrioritizedSAC", "PER_DEFAULTS"]

PER_DEFAULTS = {"alpha": 0.6, "beta0": 0.4, "eps": 1e-6}  # Schaul et al.'s proportional variant


class SumTree:
    """Priorities of ``capacity`` slots in a binary tree of sums: set one in O(log N), find the slot where a
    cumulative sum falls in O(log N) (a batch at once, level by level)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = 1 << max(0, int(capacity - 1).bit_length())
        self.tree = np.zeros(2 * self.capacity)

    @property
    def total(self) -> float:
        return float(self.tree[1])

    def set(self, slots: np.ndarray, values: np.ndarray) -> None:
        idx = np.asarray(slots, dtype=np.int64) + self.capacity
        self.tree[idx] = values
        while idx[0] > 1:  # the leaves are all at one depth, so every level's nodes are too
            idx = np.unique(idx // 2)
            self.tree[idx] = self.tree[2 * idx] + self.tree[2 * idx + 1]

    def get(self, slots: np.ndarray) -> np.ndarray:
        return self.tree[np.asarray(slots, dtype=np.int64) + self.capacity]

    def find(self, prefix: np.ndarray) -> np.ndarray:
        """For each cumulative value in [0, total), the slot whose interval holds it."""
        idx = np.ones(len(prefix), dtype=np.int64)
        value = np.asarray(prefix, dtype=float).copy()
        while idx[0] < self.capacity:
            left = 2 * idx
            go_right = value >= self.tree[left]
            value = np.where(go_right, value - self.tree[left], value)
            idx = np.where(go_right, left + 1, left)
        return idx - self.capacity


class PrioritizedReplayBuffer(ReplayBuffer):
    """SB3's replay buffer with proportional priorities. Slots are (position, env); a new transition gets the highest
    priority seen so far, so every one is replayed at least once soon after it arrives."""

    def __init__(self, *args, alpha: float = PER_DEFAULTS["alpha"], beta0: float = PER_DEFAULTS["beta0"],
                 eps: float = PER_DEFAULTS["eps"], seed: int = 0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if not 0 <= alpha <= 1 or not 0 <= beta0 <= 1:
            raise ValueError(f"PER needs alpha and beta0 in [0, 1], got {alpha}, {beta0}")
        self.alpha, self.beta, self.eps = alpha, beta0, eps
        self.tree = SumTree(self.buffer_size * self.n_envs)
        self.max_priority = 1.0
        self.rng = np.random.default_rng(seed)
        self.last_slots: np.ndarray | None = None
        self.last_weights: th.Tensor | None = None

    def add(self, *args, **kwargs) -> None:
        pos = self.pos
        super().add(*args, **kwargs)
        slots = pos * self.n_envs + np.arange(self.n_envs)
        self.tree.set(slots, np.full(self.n_envs, self.max_priority ** self.alpha))

    def sample(self, batch_size: int, env=None):
        total = self.tree.total
        # Stratified: one draw in each of batch_size equal segments of the total, as Schaul et al. do.
        prefix = (np.arange(batch_size) + self.rng.random(batch_size)) * (total / batch_size)
        slots = np.minimum(self.tree.find(np.minimum(prefix, np.nextafter(total, 0))), self.size() * self.n_envs - 1)
        probs = self.tree.get(slots) / total
        weights = (self.size() * self.n_envs * probs) ** -self.beta
        weights /= weights.max()
        self.last_slots = slots
        self.last_weights = th.as_tensor(weights, dtype=th.float32, device=self.device).reshape(-1, 1)
        return self._samples(slots // self.n_envs, slots % self.n_envs, env)

    def _samples(self, batch_inds: np.ndarray, env_indices: np.ndarray, env=None) -> ReplayBufferSamples:
        """SB3's ``_get_samples`` with the environments given rather than drawn from the global generator."""
        if self.optimize_memory_usage:
            raise ValueError("prioritized replay keeps next observations apart (optimize_memory_usage=False)")
        data = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            self._normalize_obs(self.next_observations[batch_inds, env_indices, :], env),
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
        )
        return ReplayBufferSamples(*tuple(map(self.to_torch, data)))

    def update(self, td_errors: np.ndarray) -> None:
        """New priorities for the slots of the last ``sample``."""
        priorities = np.abs(np.asarray(td_errors, dtype=float).reshape(-1)) + self.eps
        self.max_priority = max(self.max_priority, float(priorities.max()))
        self.tree.set(self.last_slots, priorities ** self.alpha)


class PrioritizedSAC(SAC):
    """SAC whose critic loss weights each sampled transition by its importance weight, and which gives the buffer each
    sample's new TD error (the mean over the critics of |Q_k(s, a) − target|). β rises linearly to 1 over
    ``total_timesteps``. The actor and the temperature update as in SB3's SAC."""

    def __init__(self, *args, per: dict | None = None, **kwargs) -> None:
        options = {**PER_DEFAULTS, **(per or {}), "seed": kwargs.get("seed") or 0}
        super().__init__(*args, replay_buffer_class=PrioritizedReplayBuffer, replay_buffer_kwargs=options, **kwargs)
        self._beta0 = options["beta0"]

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        import torch.nn.functional as F

        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)
        buffer: PrioritizedReplayBuffer = self.replay_buffer  # type: ignore[assignment]
        buffer.beta = self._beta0 + (1.0 - self._beta0) * min(1.0, 1.0 - self._current_progress_remaining)
        for gradient_step in range(gradient_steps):
            data = buffer.sample(batch_size, env=self._vec_normalize_env)
            weights = buffer.last_weights
            discounts = data.discounts if data.discounts is not None else self.gamma
            actions_pi, log_prob = self.actor.action_log_prob(data.observations)
            log_prob = log_prob.reshape(-1, 1)
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()
            else:
                ent_coef = self.ent_coef_tensor
            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(data.next_observations)
                next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target = data.rewards + (1 - data.dones) * discounts * next_q
            current = self.critic(data.observations, data.actions)
            critic_loss = 0.5 * sum((weights * F.mse_loss(q, target, reduction="none")).mean() for q in current)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            with th.no_grad():
                td = th.stack([(q - target).abs() for q in current]).mean(dim=0)
            buffer.update(td.cpu().numpy())
            q_pi = th.cat(self.critic(data.observations, actions_pi), dim=1)
            min_q_pi, _ = th.min(q_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_q_pi).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)
        self._n_updates += gradient_steps
