"""Run the geometry planner alone over many episodes of several tasks (``twincell scripted``)."""

from __future__ import annotations

from tqdm import tqdm

from learn.episodes import D_S_DEFAULT, run_scripted_episode, summarize
from twin.cell import Cell, CellConfig

__all__ = ["run_scripted_tasks"]


def run_scripted_tasks(tasks: list[str], episodes: int, seed: int = 0, obstacle: str | None = "plate",
                       motion: str = "1d", step_size: float = D_S_DEFAULT, progress: bool = True) -> dict:
    """{"tasks": {task: summary}} with the rates of ``learn.episodes.summarize``; episode i uses seed+i."""
    report: dict = {"tasks": {}}
    for task in tasks:
        cell = Cell(CellConfig(task=task, obstacle=obstacle, motion=motion))
        bar = tqdm(range(episodes), desc=task, unit="ep", disable=not progress, leave=False)
        outcomes = [run_scripted_episode(cell, seed + i, step_size) for i in bar]
        report["tasks"][task] = summarize(outcomes)
    return report
