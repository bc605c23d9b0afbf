"""The moving obstacle: its shapes, its rail, and its motion as a closed-form function of time.

The motion is a pure function of (start, velocity, bounds, t), so a logged episode's world is fully
described by five numbers per axis and replays exactly without integrating anything.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twincell.errors import UnknownNameError

__all__ = ["OBSTACLE_SHAPES", "MOTIONS", "ObstacleMotion", "obstacle_half_extents", "sample_motion", "rail_position", "RAIL"]

# Full extents (x, y, z) in metres: the paper's PLA plate and its two variants.
OBSTACLE_SHAPES: dict[str, tuple[float, float, float]] = {
    "plate": (0.10, 0.10, 0.003),
    "plate-large": (0.20, 0.10, 0.003),
    "bar": (0.05, 0.20, 0.003),
}
MOTIONS = ("1d", "2d", "3d")

# Travel of the obstacle's centre. The rail runs over the target region (x 0.35-0.45, y ±0.20) at a
# height that the wrist and gripper cross on every approach: 80 cm along y, 30 cm along x, 20 cm in z.
RAIL = {
    "x": (0.40, 0.25, 0.55),  # (fixed value, low, high)
    "y": (0.0, -0.40, 0.40),
    "z": (0.18, 0.18, 0.38),
}
SPEED_RANGE = (0.05, 0.10)  # m/s


def obstacle_half_extents(shape: str) -> np.ndarray:
    if shape not in OBSTACLE_SHAPES:
        raise UnknownNameError("obstacle", shape, OBSTACLE_SHAPES)
    return np.asarray(OBSTACLE_SHAPES[shape]) / 2


@dataclass(frozen=True)
class ObstacleMotion:
    """Constant-speed motion in a box that turns back at the ends of travel (a triangle wave per axis)."""

    start: tuple[float, float, float]
    velocity: tuple[float, float, float]
    low: tuple[float, float, float]
    high: tuple[float, float, float]

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """Centre position at time(s) t: shape (3,) or (len(t), 3)."""
        return rail_position(np.asarray(self.start), np.asarray(self.velocity), np.asarray(self.low),
                             np.asarray(self.high), np.asarray(t, dtype=float)[..., None])

    def velocity_at(self, t: float) -> np.ndarray:
        lo, hi = np.asarray(self.low), np.asarray(self.high)
        span = np.where(hi > lo, hi - lo, 1.0)
        u = np.mod(np.asarray(self.start) - lo + np.asarray(self.velocity) * t, 2 * span)
        return np.where(hi > lo, np.where(u <= span, 1.0, -1.0) * np.asarray(self.velocity), 0.0)


def rail_position(start: np.ndarray, velocity: np.ndarray, low: np.ndarray, high: np.ndarray,
                  t: np.ndarray) -> np.ndarray:
    """The triangle wave of ``ObstacleMotion.position``, broadcast over any leading dims (many cells at once)."""
    span = high - low
    moving = span > 0
    safe = np.where(moving, span, 1.0)
    u = np.mod(start - low + velocity * t, 2 * safe)
    folded = np.where(u <= safe, u, 2 * safe - u)
    return np.where(moving, low + folded, start)


def sample_motion(motion: str, rng: np.random.Generator) -> ObstacleMotion:
    """Random start and 5-10 cm/s speed for one episode, drawn from the episode's generator."""
    if motion not in MOTIONS:
        raise UnknownNameError("motion", motion, MOTIONS)
    axes = {"1d": ("y",), "2d": ("x", "y"), "3d": ("x", "y", "z")}[motion]
    low, high, start = [], [], []
    for name in ("x", "y", "z"):
        fixed, lo, hi = RAIL[name]
        if name in axes:
            low.append(lo), high.append(hi), start.append(float(rng.uniform(lo, hi)))
        else:
            low.append(fixed), high.append(fixed), start.append(fixed)
    direction = rng.normal(size=len(axes))
    direction /= np.linalg.norm(direction)
    speed = float(rng.uniform(*SPEED_RANGE))
    velocity = [0.0, 0.0, 0.0]
    for name, d in zip(axes, direction):
        velocity["xyz".index(name)] = float(speed * d)
    return ObstacleMotion(tuple(start), tuple(velocity), tuple(low), tuple(high))
