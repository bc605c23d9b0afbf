"""What ``perceive`` returns: the known objects (``Detection``), the unknown ones (``UnknownObject``), and
the frame's ``PerceptionResult`` holding both."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Detection", "UnknownObject", "PerceptionResult"]


@dataclass(frozen=True)
class Detection:
    """A known object: its label, pose (4x4 world, in the twin's convention: what ``CellState.target_pose``
    or ``obstacle_pose`` says), label score, mask size, kind ("target", "obstacle" or "fixture") and the
    label score of every model that was tried on the mask; ``params``: the model's parameters of the fit
    (what ``perceive``'s ``prior`` takes to track the object into the next frame)."""

    label: str
    pose: np.ndarray
    score: float
    pixel_count: int
    kind: str = "target"
    scores: dict[str, float] = field(default_factory=dict)
    params: np.ndarray | None = None


@dataclass(frozen=True)
class UnknownObject:
    """Something in the workspace that no known model explains: median world point, extent (m) of its
    points, mask size, and the best of the models tried with its (too low) label score."""

    centroid: np.ndarray
    extent: np.ndarray
    pixel_count: int
    best_label: str | None
    best_score: float


@dataclass(frozen=True)
class PerceptionResult:
    """What ``perceive`` found: known objects (one per label at most), unknown objects, and why nothing
    was looked at (``reason``: a bad frame) or found."""

    detections: list[Detection]
    unknown: list[UnknownObject]
    reason: str | None = None

    def fits(self) -> dict[str, np.ndarray]:
        """label -> the fit's parameters of each detection: the ``prior`` that tracks them into the next frame."""
        return {d.label: d.params for d in self.detections if d.params is not None}

    def by_label(self, label: str) -> Detection | None:
        """The detection of ``label``, or None."""
        found = [d for d in self.detections if d.label == label]
        return max(found, key=lambda d: d.score) if found else None
