"""Per-field tolerances for ``twincell verify --tolerance``: where a log cannot re-run to the same bits
(another instruction set, an ARM laptop), how far a re-run may stray and still be the same episode.

On x86-64 under the numerics profile a re-run is byte for byte identical, and that stays verify's
default verdict. The tolerances say what a difference in the last bits of a computation may add up
to over an episode, in the field's own unit: far below what the cell can act on (the gripper's
3 mm arrival threshold, the policy's Gaussian action noise), far above float64 rounding. A field that
is not a number (a mode, a stage, a flag, a name, a count) must be equal.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass

__all__ = ["TOLERANCES", "Tolerance", "tolerance_for", "field_class", "normalise"]


@dataclass(frozen=True)
class Tolerance:
    unit: str
    limit: float
    why: str


#: The one table: field class -> what a re-run may differ by.
TOLERANCES: dict[str, Tolerance] = {
    "position": Tolerance("m", 1e-5, "positions, extents and distances (D_ro, D_gt, D_gp, D_T): 10 µm"),
    "angle": Tolerance("rad", 1e-5, "joint positions and targets"),
    "rotation": Tolerance("1", 1e-5, "rotation-matrix entries and quaternion components"),
    "action": Tolerance("1", 1e-4, "the policy's float32 observation (scaled) and action in [-1, 1]"),
    "score": Tolerance("1", 1e-4, "perception's label scores and the reward"),
    "time": Tolerance("s", 1e-9, "cell time: computed from step counts, so only rounding"),
}

# (pattern over the field path with indices removed, class), first match wins.
_RULES: tuple[tuple[re.Pattern[str], str], ...] = tuple((re.compile(p), c) for p, c in (
    (r"(^|\.)(stamp|duration|perception_age)$", "time"),
    (r"(^|\.)(observation|action)$", "action"),
    (r"(^|\.)(score|best_score|reward|scores)$", "score"),
    (r"(^|\.)(joint_positions|joint_targets)$", "angle"),
    (r"(^|\.)orientation\.[xyzw]$", "rotation"),
    (r"(^|\.)(translation|position)\.[xyz]$", "position"),
    (r"(^|\.)rotation\.[xyzw]$", "rotation"),
    (r"(^|\.)(d_ro|d_gt|d_gp|d_t|gripper_width|centroid|extent|goal_position|size\.[xyz])$", "position"),
))
_INDEX = re.compile(r"\[[^\]]*\]")


def normalise(path: str) -> str:
    """A field path without its indices: ``detections[0].pose.m[7]`` -> ``detections.pose.m``."""
    return _INDEX.sub("", path)


def field_class(path: str) -> str | None:
    """The tolerance class of a numeric field, by its path; None: it must be equal."""
    bare = normalise(path)
    if bare.endswith(".m") or bare == "m":  # a Matrix4, row-major: the last column is the translation
        index = re.findall(r"\[(\d+)\]$", path)
        return "position" if index and int(index[0]) in (3, 7, 11) else "rotation"
    for pattern, cls in _RULES:
        if pattern.search(bare):
            return cls
    return None


def tolerance_for(path: str) -> Tolerance | None:
    cls = field_class(path)
    return TOLERANCES[cls] if cls else None


def within(diffs: Iterable) -> bool:
    """Every difference is a number within its field's tolerance."""
    for d in diffs:
        tol = tolerance_for(d.field)
        if d.delta is None or tol is None or not d.delta <= tol.limit:
            return False
    return True
