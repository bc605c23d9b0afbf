"""Session logs the replay tests share: real sessions on the bus, ground truth (no rendering), short."""

from __future__ import annotations

from pathlib import Path

import pytest

from capture.session import SessionConfig, run_session


@pytest.fixture(scope="session")
def session_log(tmp_path_factory) -> Path:
    """Two pick_place episodes of 160 steps: geometry and policy steps near the moving plate."""
    path = tmp_path_factory.mktemp("replay") / "pp.mcap"
    run_session(SessionConfig(task="pick_place", episodes=2, record=str(path), ground_truth=True, max_steps=160),
                progress=lambda _: None)
    return path


@pytest.fixture(scope="session")
def collision_log(tmp_path_factory) -> Path:
    """A switch distance of 2 cm: the straight-line planner runs the arm into the plate."""
    path = tmp_path_factory.mktemp("replay") / "collision.mcap"
    run_session(SessionConfig(task="pick_place", episodes=1, record=str(path), ground_truth=True, max_steps=160,
                              d_t=0.02), progress=lambda _: None)
    return path
