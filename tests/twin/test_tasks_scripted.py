"""The tasks are solvable and their predicates are right: the geometry planner alone solves them with no obstacle."""

from __future__ import annotations

import numpy as np
import pytest

from learn.episodes import planner_observation, run_scripted_episode, summarize
from planning.kinematics import ik_tcp_nearest
from planning.scripted import ScriptState, scripted_step
from planning.stages import Stage
from twin.cell import Cell, CellConfig
from twin.tasks import TASKS

EPISODES = 100


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(TASKS))
def test_scripted_planner_solves_every_task_without_obstacle(task):
    cell = Cell(CellConfig(task=task, obstacle=None))
    report = summarize([run_scripted_episode(cell, seed) for seed in range(EPISODES)])
    assert report["success_rate"] >= 0.99, report


@pytest.mark.parametrize("task", sorted(TASKS))
def test_stages_advance_approaching_manipulating_executing(task):
    cell = Cell(CellConfig(task=task, obstacle=None))
    state = cell.reset(2)
    script, q, stages = ScriptState(), state.qpos, [state.stage]
    while not state.success and state.step < 300:
        script, goal, grip, _ = scripted_step(task, script, planner_observation(state), 0.037)
        r = ik_tcp_nearest(goal, q)
        q = r.q if r.reachable else q
        state = cell.step(q, grip)
        stages.append(state.stage)
    assert state.success
    firsts = [stages.index(s) for s in (Stage.APPROACHING, Stage.MANIPULATING, Stage.EXECUTING)]
    assert firsts == sorted(firsts), stages  # each stage is entered after the one before


def test_obstacle_makes_the_blind_geometry_planner_collide():
    cell = Cell(CellConfig(task="pick_place", obstacle="plate"))
    outcomes = [run_scripted_episode(cell, seed) for seed in range(30)]
    report = summarize(outcomes)
    assert report["collision_rate"] > 0.1, report
    assert all(o.collision != o.success for o in outcomes if not o.overtime)


def test_drawer_predicate_needs_the_drawer_open():
    cell = Cell(CellConfig(task="drawer_open", obstacle=None))
    cell.reset(0)
    assert not cell.task.success()
    cell.task.art.set_qpos(np.array([-0.09]))
    assert cell.task.success() and cell.task.progress() == pytest.approx(0.09, abs=1e-6)
