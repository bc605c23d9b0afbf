"""``verify --tolerance``: identical, equivalent within the table's tolerances, or diverged, each with its
exit code; byte for byte stays the default."""

from __future__ import annotations

from pathlib import Path

import pytest

from capture.cores import twin_update
from replay import tolerance
from replay.verify import EXIT_CODES, verify

GOLDEN = Path(__file__).resolve().parents[2] / "datasets" / "light_switch.mcap"


@pytest.mark.parametrize("path, cls", [
    ("d_ro", "position"), ("tcp_goal.m[3]", "position"), ("tcp_goal.m[0]", "rotation"),
    ("detections[2].pose.m[11]", "position"), ("joint_positions[4]", "angle"), ("action[0]", "action"),
    ("transforms[1].translation.z", "position"), ("transforms[1].rotation.w", "rotation"),
    ("poses[0].orientation.x", "rotation"), ("stamp", "time"), ("header.stamp", "time"),
    ("detections[0].score", "score"), ("stage", None), ("mode", None), ("header.sequence", None),
])
def test_each_field_falls_in_one_class_of_the_table(path, cls):
    assert tolerance.field_class(path) == cls


def _perturbed(monkeypatch, delta: float) -> None:
    """The twin core's D_gt off by ``delta`` m in every state it makes."""
    update = twin_update.TwinCore.update

    def off(self, *args, **kwargs):
        outputs = update(self, *args, **kwargs)
        for o in outputs:
            if o.suffix == "twin/state":
                o.message.d_gt += delta
        return outputs

    monkeypatch.setattr(twin_update.TwinCore, "update", off)


def test_a_difference_below_the_tolerance_is_equivalent_with_its_largest_delta(monkeypatch):
    _perturbed(monkeypatch, 3e-7)
    report = verify(str(GOLDEN), cores=("twin",), workers=1, tolerant=True)
    assert report.verdict == "equivalent" and EXIT_CODES[report.verdict] == 3
    twin = report.cores["twin"]
    assert twin.divergent == 0 and 0 < twin.equivalent < twin.checked  # each state differs, its scene does not
    assert report.max_delta["d_gt"] == pytest.approx(3e-7, rel=1e-3)


def test_a_difference_above_the_tolerance_diverges(monkeypatch):
    _perturbed(monkeypatch, 3e-4)
    report = verify(str(GOLDEN), cores=("twin",), workers=1, tolerant=True)
    assert report.verdict == "diverged" and EXIT_CODES[report.verdict] == 1
    assert report.first_divergence.fields[0].field == "d_gt"


def test_without_tolerances_the_smallest_difference_diverges(monkeypatch):
    _perturbed(monkeypatch, 3e-7)
    report = verify(str(GOLDEN), cores=("twin",), workers=1)
    assert report.verdict == "diverged"


def test_an_unperturbed_re_run_is_identical_with_or_without_tolerances():
    for tolerant in (False, True):
        report = verify(str(GOLDEN), cores=("twin",), workers=1, tolerant=tolerant)
        assert report.verdict == "identical" and EXIT_CODES["identical"] == 0
