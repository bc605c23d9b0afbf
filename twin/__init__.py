"""The SAPIEN twin of the JAKA Zu3 cell (may import numpy, sapien and planning's kinematic facts)."""

from twin.cell import Cell, CellConfig, CellState, Frame
from twin.obstacle import MOTIONS, OBSTACLE_SHAPES
from twin.tasks import TASKS, Stage

__all__ = ["Cell", "CellConfig", "CellState", "Frame", "TASKS", "OBSTACLE_SHAPES", "MOTIONS", "Stage"]
