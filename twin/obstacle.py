"""The moving obstacle: its shapes, its rail, and its motion as a closed-form function of time.

The motion is a pure function of (start, velocity, bounds, t), so a logged episode's world is fully
described by five numbers per axis and replays exactly without integrating anything.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twincell.errors import ConfigError, UnknownNameError

__all__ = ["OBSTACLE_SHAPES", "MOTIONS", "ObstacleMotion", "LoggedPath", "obstacle_half_extents", "sample_motion",
           "rail_position", "rail_bounds", "home_clearance", "RAIL", "START_CLEARANCE"]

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
START_CLEARANCE = 0.10  # m between the obstacle's start and the arm at home (``sample_motion``)
_MAX_DRAWS = 1000
_AXES = {"1d": ("y",), "2d": ("x", "y"), "3d": ("x", "y", "z")}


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


@dataclass(frozen=True)
class LoggedPath:
    """The obstacle's centre as a log saw it: samples (``times`` s of cell time, ``positions`` m), linear between
    them. The obstacle's motion does not depend on the arm, so the path stays valid under another planner.

    Before the first sample it is at the first; past the last it goes on along its rail at the velocity of the
    last ``tail`` s of samples, turning back at the rail's ends as the plate does (``ObstacleMotion``): a re-run
    that outlasts the log meets a plate that keeps moving, not one that stops. ``beyond(t)`` says how far past
    the log a time is, for a re-run to report."""

    times: tuple[float, ...]
    positions: tuple[tuple[float, float, float], ...]
    low: tuple[float, float, float]
    high: tuple[float, float, float]
    tail: float = 0.5

    def __post_init__(self) -> None:
        t, p = np.asarray(self.times, float), np.asarray(self.positions, float)
        if len(t) < 2 or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
            raise ValueError(f"a logged path needs two or more samples at increasing times, got {len(t)}")
        if p.shape != (len(t), 3):
            raise ValueError("a logged path needs one (x, y, z) position per time")
        # The samples as arrays, once: the cell asks for the position every physics substep.
        object.__setattr__(self, "_t", t)
        object.__setattr__(self, "_p", p)
        object.__setattr__(self, "_tail", self._tail_motion())

    @property
    def end(self) -> float:
        return float(self.times[-1])

    def beyond(self, t: float) -> float:
        """s past the last logged sample (0 within the log)."""
        return max(0.0, float(t) - self.end)

    def _tail_motion(self) -> ObstacleMotion:
        t, p = self._t, self._p
        first = max(int(np.searchsorted(t, t[-1] - self.tail)), 0)
        first = min(first, len(t) - 2)
        velocity = (p[-1] - p[first]) / (t[-1] - t[first])
        low, high = np.asarray(self.low), np.asarray(self.high)
        velocity = np.where(high > low, velocity, 0.0)
        return ObstacleMotion(tuple(map(float, np.clip(p[-1], low, high))), tuple(map(float, velocity)), self.low,
                              self.high)

    def position(self, t: float | np.ndarray) -> np.ndarray:
        """Centre position at time(s) t: shape (3,) or (len(t), 3)."""
        tt = np.asarray(t, dtype=float)
        times, p = self._t, self._p
        inside = np.stack([np.interp(np.clip(tt, times[0], times[-1]), times, p[:, k]) for k in range(3)], axis=-1)
        if np.all(tt <= times[-1]):
            return inside
        after = self._tail.position(np.maximum(tt - times[-1], 0.0))
        return np.where((tt > times[-1])[..., None], after, inside)

    def velocity_at(self, t: float) -> np.ndarray:
        if t > self.end:
            return self._tail.velocity_at(t - self.end)
        times, p = self._t, self._p
        i = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2))
        return (p[i + 1] - p[i]) / (times[i + 1] - times[i])


def rail_bounds(motion: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The rail's (low, high) per axis for ``motion``: the fixed value on the axes it does not move along."""
    if motion not in MOTIONS:
        raise UnknownNameError("motion", motion, MOTIONS)
    axes = _AXES[motion]
    low = tuple(RAIL[n][1] if n in axes else RAIL[n][0] for n in "xyz")
    high = tuple(RAIL[n][2] if n in axes else RAIL[n][0] for n in "xyz")
    return low, high


def rail_position(start: np.ndarray, velocity: np.ndarray, low: np.ndarray, high: np.ndarray,
                  t: np.ndarray) -> np.ndarray:
    """The triangle wave of ``ObstacleMotion.position``, broadcast over any leading dims (many cells at once)."""
    span = high - low
    moving = span > 0
    safe = np.where(moving, span, 1.0)
    u = np.mod(start - low + velocity * t, 2 * safe)
    folded = np.where(u <= safe, u, 2 * safe - u)
    return np.where(moving, low + folded, start)


def home_clearance(position: np.ndarray, shape: str) -> float:
    """The distance (m) between an obstacle of ``shape`` centred at ``position`` and the arm at home."""
    from twin.distance import box_box_distance
    from twin.robot import home_boxes

    poses, halves = home_boxes()
    obstacle = np.tile(np.eye(4), (len(poses), 1, 1))
    obstacle[:, :3, 3] = position
    half = np.tile(obstacle_half_extents(shape), (len(poses), 1))
    return float(box_box_distance(poses, halves, obstacle, half).min())


def sample_motion(motion: str, rng: np.random.Generator, shape: str | None = "plate") -> ObstacleMotion:
    """Random start and 5-10 cm/s speed for one episode, drawn from the episode's generator.

    A start closer to the arm at home than START_CLEARANCE is drawn again (``shape`` None: no obstacle, nothing
    to keep clear). The 1D and 2D rails never start the plate or the bar that close (10.8 cm at least; the large
    plate, on the 2D rail, in 2.6% of its starts); on the 3D rail, which crosses the gripper's height, a quarter
    of the starts would have the plate within 10 cm of the arm and a tenth within 5 cm before the arm has moved:
    a collision no planner can avoid, not a test of one."""
    low, high = rail_bounds(motion)
    axes = _AXES[motion]
    for _ in range(_MAX_DRAWS):
        start = [float(rng.uniform(lo, hi)) if name in axes else lo for name, lo, hi in zip("xyz", low, high)]
        if shape is None or home_clearance(np.asarray(start), shape) >= START_CLEARANCE:
            break
    else:
        raise ConfigError(f"no start on the {motion} rail is {START_CLEARANCE} m clear of the arm at home in "
                          f"{_MAX_DRAWS} draws: the rail (twin.obstacle.RAIL) must leave room beside the arm")
    direction = rng.normal(size=len(axes))
    direction /= np.linalg.norm(direction)
    speed = float(rng.uniform(*SPEED_RANGE))
    velocity = [0.0, 0.0, 0.0]
    for name, d in zip(axes, direction):
        velocity["xyz".index(name)] = float(speed * d)
    return ObstacleMotion(tuple(start), tuple(velocity), low, high)
