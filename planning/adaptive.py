"""The adaptive switch (paper §3.3.1): geometry far from the obstacle, the RL policy near it."""

from __future__ import annotations

from enum import Enum

__all__ = ["Mode", "choose_mode"]


class Mode(str, Enum):
    GEOMETRY = "geometry"
    RL = "rl"


def choose_mode(d_ro: float, d_t: float) -> Mode:
    """GEOMETRY while D_ro > D_T (the straight line is safe to take), RL once D_ro ≤ D_T."""
    if not d_t > 0:
        raise ValueError(f"switch distance D_T must be a positive distance in metres, got {d_t!r}")
    return Mode.GEOMETRY if d_ro > d_t else Mode.RL
