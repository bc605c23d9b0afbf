"""Session logs the replay tests share: real sessions on the bus, ground truth (no rendering), short."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader

from capture.session import SessionConfig, run_session
from twincell.spec import CellSpec, PlannerParams


@pytest.fixture
def chunk_middle():
    """``middle_of_last_chunk``, for tests that damage a log."""
    return middle_of_last_chunk


def middle_of_last_chunk(path: Path) -> int:
    """A byte in the middle of a log's last chunk with messages: damage there leaves every chunk before
    it whole, wherever the recorder's chunk boundaries fell (they follow the live session's timing)."""
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    last = max((c for c in chunks if c.message_end_time > c.message_start_time), key=lambda c: c.chunk_start_offset)
    assert last is not chunks[0], f"{path} needs two chunks with messages"
    return last.chunk_start_offset + last.chunk_length // 2


@pytest.fixture(scope="session")
def session_log(tmp_path_factory) -> Path:
    """Two pick_place episodes of 160 steps: geometry and policy steps near the moving plate (the paper's
    switch, without the task zone, under which the first would end sooner)."""
    path = tmp_path_factory.mktemp("replay") / "pp.mcap"
    run_session(SessionConfig(spec=CellSpec(task="pick_place", max_steps=160), planner=PlannerParams(task_zone=0.0), episodes=2, record=str(path), ground_truth=True), progress=lambda _: None)
    return path


@pytest.fixture(scope="session")
def collision_log(tmp_path_factory) -> Path:
    """A switch distance of 2 cm: the straight-line planner runs the arm into the plate."""
    path = tmp_path_factory.mktemp("replay") / "collision.mcap"
    run_session(SessionConfig(spec=CellSpec(task="pick_place", max_steps=160), planner=PlannerParams(d_t=0.02), episodes=1, record=str(path), ground_truth=True), progress=lambda _: None)
    return path
