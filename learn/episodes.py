"""Episode runners over the twin and the paper's outcome metrics.

An episode ends on success or collision (terminated) or at the step limit (truncated, 'overtime'),
kept apart as Gymnasium does. The scripted runner is the geometry planner alone.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from planning.kinematics import ik_tcp_nearest
from planning.scripted import PlannerObservation, ScriptState, scripted_step
from twin.cell import Cell, CellState

__all__ = ["EPISODE_LIMIT", "EpisodeOutcome", "run_scripted_episode", "summarize", "planner_observation"]

EPISODE_LIMIT = 1500  # steps (paper §4.2.1)
D_S_DEFAULT = 0.037  # the paper's BO result


@dataclass(frozen=True)
class EpisodeOutcome:
    task: str
    seed: int
    steps: int
    success: bool
    collision: bool
    overtime: bool
    ik_failures: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def planner_observation(state: CellState) -> PlannerObservation:
    return PlannerObservation(tcp_pose=state.tcp_pose, grasp_pose=state.grasp_pose, goal_position=state.goal_position)


def run_scripted_episode(cell: Cell, seed: int, step_size: float = D_S_DEFAULT,
                         limit: int = EPISODE_LIMIT) -> EpisodeOutcome:
    """The geometry planner alone, blind to the obstacle (the paper's point: it collides)."""
    state = cell.reset(seed)
    script = ScriptState()
    ik_failures = 0
    q_cmd = state.qpos
    while True:
        if state.success or state.collided or state.step >= limit:
            break
        script, tcp_goal, gripper_open, _ = scripted_step(cell.config.task, script, planner_observation(state), step_size)
        result = ik_tcp_nearest(tcp_goal, q_cmd)
        if result.reachable:
            q_cmd = result.q
        else:
            ik_failures += 1  # hold the last reachable target
        state = cell.step(q_cmd, gripper_open)
    return EpisodeOutcome(task=cell.config.task, seed=seed, steps=state.step, success=state.success,
                          collision=state.collided and not state.success,
                          overtime=not state.success and not state.collided, ik_failures=ik_failures)


def summarize(outcomes: list[EpisodeOutcome]) -> dict:
    """Success, collision and overtime rates, and mean steps of the successful episodes, with standard errors."""
    n = len(outcomes)
    if n == 0:
        raise ValueError("no episodes to summarize")
    success = np.array([o.success for o in outcomes], dtype=float)
    steps = np.array([o.steps for o in outcomes if o.success], dtype=float)
    rate = float(success.mean())
    return {
        "episodes": n,
        "success_rate": rate,
        "success_se": math.sqrt(rate * (1 - rate) / n),
        "collision_rate": float(np.mean([o.collision for o in outcomes])),
        "overtime_rate": float(np.mean([o.overtime for o in outcomes])),
        "mean_steps": float(steps.mean()) if len(steps) else None,
        "steps_se": float(steps.std(ddof=1) / math.sqrt(len(steps))) if len(steps) > 1 else None,
    }
