"""The golden episodes in datasets/: every core re-run on each gives the logged bytes. A change that alters
a core's behaviour fails here; if it is meant to, ``twincell datasets bless`` regenerates them."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from replay.verify import verify

DATASETS = Path(__file__).resolve().parents[2] / "datasets"
MANIFEST = json.loads((DATASETS / "manifest.json").read_text())
GOLDEN = sorted(entry["file"] for entry in MANIFEST["episodes"].values())


def test_the_golden_set_covers_every_task_a_collision_and_a_halt():
    from replay.info import log_info

    tasks, outcomes = set(), set()
    for name in GOLDEN:
        for episode in log_info(DATASETS / name)["episodes"]:
            tasks.add(episode["task"])
            outcomes.add(episode["outcome"])
    assert tasks == {"pick_place", "drawer_open", "light_switch", "button_press", "cube_push"}
    assert {"success", "collision"} <= outcomes
    assert any(entry["halt"] for entry in MANIFEST["episodes"].values())


def test_the_golden_episodes_were_blessed_under_the_numerics_profile():
    """So that they re-run to the same bits on any x86-64 machine, not only on the one that blessed them."""
    from replay.info import log_info
    from twincell import numerics

    assert MANIFEST.get("numerics_profile") == numerics.PROFILE, MANIFEST.get("numerics_profile")
    for name in GOLDEN:
        machine = log_info(DATASETS / name)["metadata"].get("machine", {})
        assert machine.get("numerics_profile") == numerics.PROFILE, (name, machine)


@pytest.mark.parametrize("name", GOLDEN)
def test_every_core_reproduces_the_golden_episode(name):
    report = verify(str(DATASETS / name), progress=False)
    assert report.identical, (f"{name}: {report.first_divergence} — if the change is meant, run `twincell datasets "
                              f"bless`; a divergence on another machine is a finding (docs/determinism.md), not a "
                              f"reason to re-bless")
    for core in ("twin", "planner", "plant"):
        assert report.cores[core].checked > 0, (name, core)
    if report.cores["perception"].skipped is None:  # logged with images: perception re-run too
        assert report.cores["perception"].checked > 0
