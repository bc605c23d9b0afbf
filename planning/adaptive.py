"""The adaptive switch (paper §3.3.1): geometry far from the obstacle, the RL policy near it.

The paper switches on D_ro alone: the straight line while D_ro > D_T, the policy otherwise. Its policy
also approaches and manipulates; ours only avoids (it may not lower the gripper below
``planning.control.RL_FLOOR``), so with D_ro ≤ D_T the gripper never reached a target that a slowly
drifting plate kept within D_T of it (the 2D overtimes). The task zone closes that gap: within
``task_zone`` metres of where the stage's manipulation happens (the grasp while approaching and
manipulating, D_gt; the goal while executing, D_gp) the switch distance is the zone's floor instead of D_T,
i.e. the straight line is kept there until the obstacle is about as close as the policy was trained to be
penalised for (D_F of Eq. 11, 0.18 m). The floor was D_F until 2026-12-24; since, it is ZONE_FLOOR (0.15 m, near
the BO study's D_F of 0.148 m) where the policy may move freely and D_F where it may only rise (the TCP below
``planning.control.RL_FLOOR``, pushing a cube or at a grasp), which needs the room: with 0.15 m there too,
cube_push 1D lost 99.0% → 97.0% in the twin, the arm handed over too late to rise out of a lingering plate's way.
``task_zone = 0`` is the paper's rule.

An obstacle closing in at speed v gets v·CLOSING_HORIZON more (up to D_T): at the grasp the arm is
low among the fixtures, where the policy may only rise straight up, and it must hand over while there
is still time to leave the plate's path (a plate coming at 10 cm/s hands over at D_T as before).

The default zone, TASK_ZONE, is wider than any distance in the cell's workspace, so the rule holds everywhere: the
policy is asked when an obstacle within D_T is closing in (or within the floor), not when one merely passes nearby
or moves away, which is where the policy had hovered (pick_place 1D, shipped policy, speed-limited kinematic cell,
200 episodes: 356 steps a success with a 0.15 m zone, 228.5 with the zone everywhere, success 99.5% → 100%; 203
with the floor below D_F where the policy may move freely, 100%; in the twin 456, 252 and 218; README). The arm's
own approach counts as closing (D_ro is relative): a straight line toward a still plate hands over at the floor
plus a second of the approach, at most D_T.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from planning.control import RL_FLOOR
from planning.stages import Stage
from planning.zu3 import CONTROL_PERIOD

__all__ = ["Mode", "switch_distance", "zone_floor_at", "drives_geometry", "DroHistory", "TASK_ZONE", "ZONE_FLOOR",
           "CLOSING_HORIZON"]

TASK_ZONE = 1.5  # m: the task zone's radius about the grasp (stages 1-2) or the goal (stage 3); 1.5: everywhere
# (the workspace box spans 1.19 m corner to corner; until 2026-12-24 the default was 0.15 m, as those logs record)
ZONE_FLOOR = 0.15  # m: the task zone's switch distance for an obstacle not closing in, the TCP above RL_FLOOR
CLOSING_HORIZON = 1.0  # s: how far ahead the task zone looks at an obstacle closing in
CLOSING_WINDOW = 6  # control steps of D_ro its closing speed is fitted over (0.3 s at 20 Hz)


class Mode(str, Enum):
    GEOMETRY = "geometry"
    RL = "rl"


def switch_distance(d_t: float, stage=0, d_gt=np.inf, d_gp=np.inf, floor: float = ZONE_FLOOR,
                    task_zone: float = 0.0, closing=0.0):
    """The switch distance in force: D_T, or ``floor`` + ``closing``·CLOSING_HORIZON (at most D_T) within
    ``task_zone`` of the stage's manipulation point; ``closing`` is the speed (m/s, >= 0) at which D_ro
    is falling. Broadcasts over arrays of stages and distances (many cells at once)."""
    d_task = np.where(np.asarray(stage) >= Stage.EXECUTING, d_gp, d_gt)
    near = d_task < task_zone
    out = np.where(near, np.minimum(d_t, floor + np.maximum(0.0, closing) * CLOSING_HORIZON), d_t)
    return float(out) if out.ndim == 0 else out


def zone_floor_at(tcp_z, zone_floor: float, d_f: float):
    """The zone's floor in force for a TCP at height ``tcp_z`` (m; broadcasts): ``zone_floor`` where the policy
    may move freely, the larger of it and D_F below ``RL_FLOOR``, where it may only rise."""
    out = np.where(np.asarray(tcp_z) < RL_FLOOR, max(zone_floor, d_f), zone_floor)
    return float(out) if out.ndim == 0 else out


def drives_geometry(mode: str, d_ro, d_switch):
    """Where the geometry planner drives the next step, per planner mode: always (``geometry``), never
    (``pure``: the policy acts on every step), or while D_ro is above the switch distance in force
    (``adaptive``, the paper's method). Broadcasts over arrays of cells."""
    if mode == "geometry":
        return np.ones(np.shape(d_ro), bool)
    if mode == "pure":
        return np.zeros(np.shape(d_ro), bool)
    return np.asarray(d_ro) > d_switch


class DroHistory:
    """The last CLOSING_WINDOW control steps' D_ro of ``n`` cells, and the speed at which it is falling
    (a least-squares slope, so that the noise D_n on single readings averages out). An episode's first
    D_ro fills its window (speed 0); an absent obstacle (D_ro infinite) counts as 10 m away."""

    def __init__(self, n: int = 1) -> None:
        self.values = np.zeros((n, CLOSING_WINDOW))
        self._fresh = np.ones(n, bool)  # cells whose next D_ro starts an episode
        t = np.arange(CLOSING_WINDOW) * CONTROL_PERIOD
        self._weights = (t - t.mean()) / np.sum((t - t.mean()) ** 2)

    def _rows(self, rows) -> np.ndarray:
        return np.ones(len(self.values), bool) if rows is None else np.asarray(rows, bool)

    def reset(self, rows=None) -> None:
        """New episodes in ``rows`` (a boolean mask over the cells; None: all): their next D_ro fills
        the window."""
        self._fresh[self._rows(rows)] = True

    def push(self, d_ro, rows=None) -> None:
        """The D_ro (one per cell, or one for all) after a control step of the cells in ``rows``."""
        rows = self._rows(rows)
        d = np.broadcast_to(np.asarray(d_ro, float), (len(self.values),))
        d = np.where(np.isfinite(d), np.minimum(d, 10.0), 10.0)
        start, move = rows & self._fresh, rows & ~self._fresh
        self.values[start] = d[start][:, None]
        self.values[move] = np.concatenate([self.values[move][:, 1:], d[move][:, None]], axis=1)
        self._fresh[rows] = False

    def closing(self) -> np.ndarray:
        """Metres per second at which each cell's D_ro is falling (0 where it is not)."""
        return np.maximum(0.0, -(self.values @ self._weights))
