"""Gymnasium environments over the SAPIEN twin, one per task (``twincell/PickPlace-v0`` and so on).

``mode="adaptive"`` is the paper's method: while D_ro > D_T the geometry planner moves the arm and the
policy is not asked (within ``task_zone`` of the stage's manipulation point the switch distance is D_F,
more for an obstacle closing in: ``planning.adaptive``); the agent acts only once D_ro is at or below
it, and an agent step carries every cell step (and every reward) until it is asked again — a semi-MDP
over the cell. ``mode="pure"``: the policy acts on every cell step. Either way ``info["cell_steps"]``
counts the cell's steps honestly: a geometry step is a step of the cell. Success or collision terminates; 1,500 cell steps truncate (overtime).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import gymnasium as gym
import numpy as np

from learn.control import ACT_DIM, OBS_DIM, GeometryController, JointMotion, observation, rl_goal
from learn.reward import RewardConfig, StepEvents, reward_terms
from planning.adaptive import TASK_ZONE, DroHistory, Mode, choose_mode
from twin.cell import Cell, CellConfig, CellState
from twin.tasks import TASKS
from twincell.errors import ConfigError, UnknownNameError, check_keys

__all__ = ["EnvConfig", "TwinCellEnv", "ENV_IDS", "register_envs", "TRAIN_SEED_LIMIT"]

MODES = ("adaptive", "pure")
ENV_IDS = {
    "pick_place": "twincell/PickPlace-v0",
    "drawer_open": "twincell/DrawerOpen-v0",
    "light_switch": "twincell/LightSwitch-v0",
    "button_press": "twincell/ButtonPress-v0",
    "cube_push": "twincell/CubePush-v0",
}
# Training episodes draw their cell seeds below this bound; evaluation seeds start at it, so the two never overlap.
TRAIN_SEED_LIMIT = 2**30


@dataclass(frozen=True)
class EnvConfig:
    """Defaults are the paper's final configuration: D_T = 0.29 m, D_F = 0.18 m, D_S = 0.037, with the
    task zone of ``planning.adaptive`` (``task_zone=0``: the paper's switch on D_T alone)."""

    task: str = "pick_place"
    mode: str = "adaptive"
    obstacle: str | None = "plate"
    motion: str = "1d"
    d_t: float = 0.29
    d_s: float = 0.037
    task_zone: float = TASK_ZONE
    distance_noise: float = 0.005  # D_n, metres
    max_steps: int = 1500
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise UnknownNameError("task", self.task, TASKS)
        if self.mode not in MODES:
            raise UnknownNameError("mode", self.mode, MODES)
        if not 0 < self.d_t < 2:
            raise ConfigError(f"D_T must be a switch distance in metres in (0, 2), got {self.d_t!r}")
        if not 0 < self.d_s <= 0.1:
            raise ConfigError(f"D_S must be a step size in (0, 0.1], got {self.d_s!r}")
        if not 0 <= self.task_zone < 2:
            raise ConfigError(f"task_zone must be a radius in metres in [0, 2) (0: the paper's switch), "
                              f"got {self.task_zone!r}")
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be at least 1, got {self.max_steps}")

    @classmethod
    def from_dict(cls, data: dict) -> "EnvConfig":
        """Strict: an unknown key is an error; a nested ``reward`` dict is checked the same way."""
        check_keys(cls, data, "env")
        data = dict(data)
        if isinstance(data.get("reward"), dict):
            check_keys(RewardConfig, data["reward"], "reward")
            data["reward"] = RewardConfig(**data["reward"])
        return cls(**data)

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["reward"] = {f.name: getattr(self.reward, f.name) for f in fields(RewardConfig)}
        return out

    def cell_config(self) -> CellConfig:
        return CellConfig(task=self.task, obstacle=self.obstacle, motion=self.motion,
                          distance_noise=self.distance_noise, exact_distance=False)


class TwinCellEnv(gym.Env):
    """One task of the paper over the SAPIEN cell; observation Eq. 5, action Eq. 6, reward Eqs. 9-16."""

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None, **overrides) -> None:
        base = config or EnvConfig()
        self.config = EnvConfig.from_dict({**base.to_dict(), **overrides}) if overrides else base
        self.cell = Cell(self.config.cell_config())
        self.observation_space = gym.spaces.Box(-5.0, 5.0, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)
        self._state: CellState | None = None
        self.episode_seed: int | None = None
        self.skipped_episodes = 0  # adaptive episodes that ended before the policy was ever asked

    # -- one cell step ----------------------------------------------------------------------
    def _cell_step(self, tcp_goal: np.ndarray, gripper_open: bool) -> tuple[float, bool, bool]:
        before = self._state
        q = self._joints.command(tcp_goal, before.qpos, float(before.tcp_pose[2, 3]))
        if q is None:
            q = before.qpos  # unreachable: hold still
            self._ik_failures += 1
        state = self.cell.step(q, gripper_open)
        self._state = state
        self._d_ro.push(state.d_ro)
        self._cell_steps += 1
        events = StepEvents(collided=state.collided and not before.collided,
                            arrived=state.stage >= 2 and before.stage == 1,
                            manipulated=state.stage == 3 and before.stage < 3,
                            finished=state.success)
        r = reward_terms(state.stage, state.d_gt, state.d_gp, state.d_ro, events, self.config.reward).total
        terminated = state.success or state.collided
        truncated = state.step >= self.config.max_steps and not terminated
        return r, terminated, truncated

    def _mode(self) -> Mode:
        if self.config.mode == "pure":
            return Mode.RL
        s, c = self._state, self.config
        return choose_mode(s.d_ro, c.d_t, s.stage, s.d_gt, s.d_gp, c.reward.d_f, c.task_zone,
                           float(self._d_ro.closing()[0]))

    def _geometry_until_rl(self) -> tuple[float, bool, bool]:
        """Let the geometry planner drive while D_ro is above the switch distance."""
        total, terminated, truncated = 0.0, False, False
        while not (terminated or truncated) and self._mode() is Mode.GEOMETRY:
            goal, gripper_open, _ = self._geometry.command(self._state)
            r, terminated, truncated = self._cell_step(goal, gripper_open)
            total += r
            self._geometry_steps += 1
        return total, terminated, truncated

    # -- Gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        while True:
            self.episode_seed = int(options.get("cell_seed", self.np_random.integers(TRAIN_SEED_LIMIT)))
            self._state = self.cell.reset(self.episode_seed)
            self._d_ro = DroHistory()
            self._d_ro.push(self._state.d_ro)
            self._geometry = GeometryController(self.config.task, self.config.d_s)
            self._joints = JointMotion()
            self._cell_steps = self._geometry_steps = self._ik_failures = 0
            _, terminated, truncated = self._geometry_until_rl()
            if not (terminated or truncated) or "cell_seed" in options:
                break
            self.skipped_episodes += 1  # nothing for the policy to learn: draw another episode
        info = self._info(Mode.GEOMETRY)
        info["done_before_rl"] = self._state.success or self._state.collided or self._state.step >= self.config.max_steps
        return observation(self._state), info

    def step(self, action):
        if self._state is None:
            raise ConfigError("call reset() before step()")
        before = self._cell_steps
        goal, gripper_open = rl_goal(self._state, action, self.config.d_s, self.cell.task.grasp)
        reward, terminated, truncated = self._cell_step(goal, gripper_open)
        if not (terminated or truncated):
            r, terminated, truncated = self._geometry_until_rl()
            reward += r
        info = self._info(Mode.RL)
        info["step_cell_steps"] = self._cell_steps - before
        return observation(self._state), float(reward), terminated, truncated, info

    def _info(self, mode: Mode) -> dict:
        s = self._state
        return {
            "stage": s.stage, "d_ro": s.d_ro, "mode": mode.value, "success": s.success,
            "collision": s.collided and not s.success,
            "overtime": s.step >= self.config.max_steps and not (s.success or s.collided),
            "cell_steps": self._cell_steps, "geometry_steps": self._geometry_steps, "episode_steps": s.step,
            "cell_seed": self.episode_seed, "ik_failures": self._ik_failures,
        }


def register_envs() -> None:
    """Register the five task ids with Gymnasium (idempotent)."""
    for task, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point="learn.envs:TwinCellEnv", kwargs={"config": EnvConfig(task=task)})


register_envs()
