"""The cell and the planner, written once: the names every layer and the CLI accept, the paper's
defaults, and the two frozen settings that nest in every configuration (``CellSpec``: what the cell is;
``PlannerParams``: how the adaptive planner moves in it), each checked here and nowhere else.

SAPIEN-free (the names come from ``planning.stages`` and ``twin.obstacle``, which need only numpy), so
the CLI builds its options from these without loading the twin.
"""

from __future__ import annotations

from dataclasses import dataclass

from planning.adaptive import TASK_ZONE, ZONE_FLOOR
from planning.stages import GRASP_TASKS, TASK_NAMES
from planning.zu3 import CONTROL_HZ, CONTROL_PERIOD
from twin.obstacle import MOTIONS, OBSTACLE_SHAPES
from twincell.errors import ConfigError, UnknownNameError

__all__ = ["TASK_NAMES", "GRASP_TASKS", "OBSTACLE_NAMES", "MOTION_NAMES", "PLANNER_MODES", "D_T", "D_F", "D_S",
           "TASK_ZONE", "ZONE_FLOOR", "MAX_STEPS", "DISTANCE_NOISE", "CONTROL_HZ", "CONTROL_PERIOD", "CellSpec",
           "PlannerParams"]

OBSTACLE_NAMES = tuple(OBSTACLE_SHAPES)
MOTION_NAMES = MOTIONS
PLANNER_MODES = ("adaptive", "pure", "geometry")  # the paper's method, the policy always, the policy never

# The paper's BO result (§4.2): switch distance D_T, safety distance D_F, step size D_S.
D_T = 0.29  # m
D_F = 0.18  # m
D_S = 0.037  # m per step and rad per step
MAX_STEPS = 1500  # control steps before an episode is overtime
DISTANCE_NOISE = 0.005  # D_n: standard deviation of the noise on D_ro, m


@dataclass(frozen=True)
class CellSpec:
    """What the cell is: the task, the obstacle (None: none) and its motion, the episode limit and the
    noise D_n on D_ro."""

    task: str = "pick_place"
    obstacle: str | None = "plate"
    motion: str = "1d"
    max_steps: int = MAX_STEPS
    distance_noise: float = DISTANCE_NOISE

    def __post_init__(self) -> None:
        if self.task not in TASK_NAMES:
            raise UnknownNameError("task", self.task, TASK_NAMES)
        if self.obstacle is not None and self.obstacle not in OBSTACLE_NAMES:
            raise UnknownNameError("obstacle", self.obstacle, OBSTACLE_NAMES)
        if self.motion not in MOTION_NAMES:
            raise UnknownNameError("motion", self.motion, MOTION_NAMES)
        if isinstance(self.max_steps, bool) or not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ConfigError(f"max_steps must be a whole number of control steps, at least 1, got {self.max_steps!r}")
        if not self.distance_noise >= 0:
            raise ConfigError(f"distance_noise is a standard deviation and must be >= 0, got {self.distance_noise!r}")

    @property
    def grasp_task(self) -> bool:
        return self.task in GRASP_TASKS


@dataclass(frozen=True)
class PlannerParams:
    """The adaptive planner's parameters (the BO tuner's search space is D_T, D_F and D_S). ``mode``:
    adaptive, pure or geometry. ``task_zone``: the radius about the stage's manipulation point within
    which the switch distance is ``zone_floor``, more for an obstacle closing in (``planning.adaptive``; 0: the
    paper's switch on D_T alone). ``zone_floor`` is not D_F, the reward's safety distance (Eq. 11), which training
    uses, though D_F is the floor where the policy may only rise (``planning.adaptive.zone_floor_at``); the two were
    one until 2026-12-24. ``joint_speed_cap``: the fastest any joint may be commanded, rad/s (0:
    each joint's rated speed, as the twin runs): a real controller's servo limit may be lower
    (``capture.robots.jaka.driver.PLANNER_JOINT_SPEED_CAP`` for a JAKA arm)."""

    mode: str = "adaptive"
    d_t: float = D_T
    d_f: float = D_F
    d_s: float = D_S
    task_zone: float = TASK_ZONE
    zone_floor: float = ZONE_FLOOR
    joint_speed_cap: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in PLANNER_MODES:
            raise UnknownNameError("planner mode", self.mode, PLANNER_MODES)
        for name in ("d_t", "d_f", "d_s", "task_zone", "zone_floor", "joint_speed_cap"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"planner {name} must be a number, got {value!r}")
        if not 0 < self.d_t < 2:
            raise ConfigError(f"D_T (d_t) must be a switch distance in metres in (0, 2), got {self.d_t!r}")
        if not 0 < self.d_f < 2:
            raise ConfigError(f"D_F (d_f) must be a safety distance in metres in (0, 2), got {self.d_f!r}")
        if not 0 < self.d_s <= 0.1:
            raise ConfigError(f"D_S (d_s) must be a step size in (0, 0.1], got {self.d_s!r}")
        if not 0 <= self.task_zone < 2:
            raise ConfigError(f"task_zone must be a radius in metres in [0, 2) (0: the paper's switch), "
                              f"got {self.task_zone!r}")
        if not 0 < self.zone_floor < 2:
            raise ConfigError(f"zone_floor (--zone-floor) must be a distance in metres in (0, 2), got "
                              f"{self.zone_floor!r}")
        if not 0 <= self.joint_speed_cap < 10:
            raise ConfigError(f"joint_speed_cap must be a joint speed in rad/s in [0, 10) (0: the rated speeds), "
                              f"got {self.joint_speed_cap!r}")
