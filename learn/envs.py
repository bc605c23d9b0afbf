"""Gymnasium environments over the SAPIEN twin, one per task (``twincell/PickPlace-v0`` and so on, registered
by ``import twincell``: ``learn.registration``).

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

from learn.registration import ENV_IDS, register_envs
from learn.reward import RewardConfig, reward_terms
from planning.adaptive import Mode
from planning.control import ACT_DIM, OBS_DIM, WAYPOINT_REACH, WAYPOINT_STEPS, observation, rl_goal, toward_batch
from planning.planner import AdaptivePlanner
from planning.stages import step_events
from planning.zu3 import CONTROL_HZ
from twin.cell import Cell, CellConfig, CellState
from twincell.errors import ConfigError, UnknownNameError, check_keys
from twincell.spec import CellSpec, PlannerParams

__all__ = ["EnvConfig", "TwinCellEnv", "ENV_IDS", "ENV_MODES", "ACTIONS", "register_envs", "TRAIN_SEED_LIMIT"]

ENV_MODES = ("adaptive", "pure")  # a geometry-only planner leaves the policy nothing to learn
# The policy's action: a step of Eq. 6 (the paper's), or a waypoint the straight-line planner reaches in a few cell
# steps (Luijckers et al. [26], the paper's "Improved PPO"; ``planning.control.WAYPOINT_REACH``).
ACTIONS = ("step", "waypoint")
# Training episodes draw their cell seeds below this bound; evaluation seeds start at it, so the two never overlap.
TRAIN_SEED_LIMIT = 2**30
_FLAT_CELL = ("task", "obstacle", "motion", "distance_noise", "max_steps")
_FLAT_PLANNER = ("mode", "d_t", "d_s", "task_zone")
_SET_PLANNER = ("zone_floor",)  # in the flat form only where not the default (the headers before it stay as they were)


@dataclass(frozen=True)
class EnvConfig:
    """The cell, the planner and the reward; defaults are the paper's final configuration (D_T = 0.29 m,
    D_F = 0.18 m, D_S = 0.037) with the task zone of ``planning.adaptive``."""

    spec: CellSpec = field(default_factory=CellSpec)
    planner: PlannerParams = field(default_factory=PlannerParams)
    reward: RewardConfig = field(default_factory=RewardConfig)
    action: str = "step"

    def __post_init__(self) -> None:
        if self.planner.mode not in ENV_MODES:
            raise UnknownNameError("environment mode", self.planner.mode, ENV_MODES)
        if self.action not in ACTIONS:
            raise UnknownNameError("action", self.action, ACTIONS)

    @property
    def task(self) -> str:
        return self.spec.task

    @classmethod
    def from_dict(cls, data: dict) -> "EnvConfig":
        """From ``to_dict``'s form. Strict: an unknown key is an error; so is one in ``reward``."""
        known = {*_FLAT_CELL, *_FLAT_PLANNER, *_SET_PLANNER, "reward", "action"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown env config keys {unknown}; valid keys: {sorted(known)}")
        reward = dict(data.get("reward") or {})
        check_keys(RewardConfig, {k: v for k, v in reward.items() if k != "d_f"}, "reward")
        planner = {k: data[k] for k in (*_FLAT_PLANNER, *_SET_PLANNER) if k in data}
        if "d_f" in reward:
            planner["d_f"] = reward.pop("d_f")
        return cls(spec=CellSpec(**{k: data[k] for k in _FLAT_CELL if k in data}), planner=PlannerParams(**planner),
                   reward=RewardConfig(**reward), action=data.get("action", "step"))

    def to_dict(self) -> dict:
        """The flat form policy files, manifests and evaluation workers carry (D_F with the reward's
        terms, where Eq. 11 uses it), the same since the first shipped policy."""
        s, p = self.spec, self.planner
        out = {"task": s.task, "mode": p.mode, "obstacle": s.obstacle, "motion": s.motion, "d_t": p.d_t,
               "d_s": p.d_s, "task_zone": p.task_zone, "distance_noise": s.distance_noise, "max_steps": s.max_steps}
        reward = {f.name: getattr(self.reward, f.name) for f in fields(RewardConfig)}
        out["reward"] = {**{k: reward[k] for k in ("lambda1", "lambda2", "lambda3", "lambda4")}, "d_f": p.d_f,
                         "alpha": reward["alpha"]}
        out.update({k: getattr(p, k) for k in _SET_PLANNER if getattr(p, k) != getattr(PlannerParams, k)})
        if reward["step_cost"]:  # not the paper's: only where set
            out["reward"]["step_cost"] = reward["step_cost"]
        if self.action != "step":  # only where it is not the paper's: every earlier policy's header stays as it was
            out["action"] = self.action
        return out

    def replace(self, **changes) -> "EnvConfig":
        """This config with some fields of its flat form changed (``d_t=0.2``, ``task="drawer_open"``; D_F
        as ``d_f``)."""
        if not changes:
            return self
        flat = self.to_dict()
        if "d_f" in changes:
            flat["reward"] = {**flat["reward"], "d_f": changes.pop("d_f")}
        return EnvConfig.from_dict({**flat, **changes})

    def cell_config(self, render: bool = False) -> CellConfig:
        """The SAPIEN cell; ``render`` adds the camera and the visual shapes (the physics is the same)."""
        return CellConfig.of(self.spec, exact_distance=False, render=render)


class TwinCellEnv(gym.Env):
    """One task of the paper over the SAPIEN cell; observation Eq. 5, action Eq. 6, reward Eqs. 9-16.

    ``render_mode="rgb_array"``: ``render()`` returns the cell camera's colour frame (uint8, HxWx3) after
    the last cell step; it needs a Vulkan device (lavapipe on the CPU is enough). ``render_fps`` is the
    control rate: an adaptive agent step may span several cell steps, and a frame shows the last."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UnknownNameError("render mode", render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        self.config = (config or EnvConfig()).replace(**overrides)
        self.cell = Cell(self.config.cell_config(render=render_mode is not None))
        self.observation_space = gym.spaces.Box(-5.0, 5.0, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACT_DIM,), dtype=np.float32)
        self._state: CellState | None = None
        self.episode_seed: int | None = None
        self.skipped_episodes = 0  # adaptive episodes that ended before the policy was ever asked

    # -- one cell step ----------------------------------------------------------------------
    def _cell_step(self, tcp_goal: np.ndarray, gripper_open: bool) -> tuple[float, bool, bool]:
        before = self._state
        q = self._planner.joint_targets(tcp_goal, before.qpos, float(before.tcp_pose[2, 3]))
        if q is None:
            q = before.qpos  # unreachable: hold still
            self._ik_failures += 1
        state = self.cell.step(q, gripper_open)
        self._state = state
        self._switch = self._planner.observe(state)
        self._cell_steps += 1
        events = step_events(before.stage, state.stage, state.success, state.collided, before.collided)
        r = reward_terms(state.stage, state.d_gt, state.d_gp, state.d_ro, events, self.config.planner.d_f,
                         self.config.reward).total
        terminated = state.success or state.collided
        truncated = state.step >= self.config.spec.max_steps and not terminated
        return r, terminated, truncated

    def _to_waypoint(self, action) -> tuple[float, bool, bool]:
        """The action as a waypoint (``WAYPOINT_REACH``), reached in straight-line steps of D_S: at least one cell step,
        at most ``WAYPOINT_STEPS``."""
        waypoint, gripper_open = rl_goal(self._state, action, WAYPOINT_REACH, self._planner.grasp_task,
                                         floor=self.config.planner.mode != "pure")
        total, terminated, truncated = 0.0, False, False
        for k in range(WAYPOINT_STEPS):
            goal, there = toward_batch(self._state.tcp_pose[None], waypoint[None], self.config.planner.d_s)
            if k and there[0]:
                break
            r, terminated, truncated = self._cell_step(goal[0], gripper_open)
            total += r
            if terminated or truncated:
                break
        return total, terminated, truncated

    def _mode(self) -> Mode:
        return self._planner.mode(self._state, self._switch)

    def _geometry_until_rl(self) -> tuple[float, bool, bool]:
        """Let the geometry planner drive while D_ro is above the switch distance."""
        total, terminated, truncated = 0.0, False, False
        while not (terminated or truncated) and self._mode() is Mode.GEOMETRY:
            goal, gripper_open, _ = self._planner.geometry_goal(self._state)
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
            self._planner = AdaptivePlanner(self.config.task, self.config.planner)
            self._switch = self._planner.observe(self._state)
            self._cell_steps = self._geometry_steps = self._ik_failures = 0
            _, terminated, truncated = self._geometry_until_rl()
            if not (terminated or truncated) or "cell_seed" in options:
                break
            self.skipped_episodes += 1  # nothing for the policy to learn: draw another episode
        info = self._info(Mode.GEOMETRY)
        info["done_before_rl"] = self._state.success or self._state.collided or self._state.step >= self.config.spec.max_steps
        return observation(self._state), info

    def step(self, action):
        if self._state is None:
            raise ConfigError("call reset() before step()")
        before = self._cell_steps
        if self.config.action == "waypoint":
            reward, terminated, truncated = self._to_waypoint(action)
        else:
            goal, gripper_open = self._planner.policy_goal(self._state, action)
            reward, terminated, truncated = self._cell_step(goal, gripper_open)
        if not (terminated or truncated):
            r, terminated, truncated = self._geometry_until_rl()
            reward += r
        info = self._info(Mode.RL)
        info["step_cell_steps"] = self._cell_steps - before
        return observation(self._state), float(reward), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The camera's colour frame of the cell as it is now (``render_mode="rgb_array"``); None without a
        render mode, as Gymnasium's API has it."""
        if self.render_mode is None:
            return None
        if self._state is None:
            raise ConfigError("call reset() before render()")
        return self.cell.render().color

    def _info(self, mode: Mode) -> dict:
        s = self._state
        return {
            "stage": s.stage, "d_ro": s.d_ro, "mode": mode.value, "success": s.success,
            "collision": s.collided and not s.success,
            "overtime": s.step >= self.config.spec.max_steps and not (s.success or s.collided),
            "cell_steps": self._cell_steps, "geometry_steps": self._geometry_steps, "episode_steps": s.step,
            "cell_seed": self.episode_seed, "ik_failures": self._ik_failures,
        }
