"""``PerceptionConfig``: the settings of ``perceive``, checked when they are made."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture.perception.models import MODELS
from twincell.errors import ConfigError

__all__ = ["PerceptionConfig", "REFINE_METHODS"]


REFINE_METHODS = ("icp", "gauss-newton")


@dataclass(frozen=True)
class PerceptionConfig:
    """Settings of ``perceive``. ``objects``: labels of the known models to look for (default all);
    ``workspace``: (xmin, xmax, ymin, ymax, zmax) of the world box that is searched; ``table_clearance``:
    height above z=0 below which a point is table; ``depth_edge``: a depth jump (m) between neighbouring
    pixels that separates masks; ``min_pixels``/``min_unknown_pixels``: smallest mask fitted / reported as
    unknown; ``voxel``: grid (m) on which a mask's cloud is thinned (0: not thinned); ``max_points``: at
    most this many points per mask are used by the fit; ``n_yaw``: yaw hypotheses of the global
    search per symmetry period; ``top_k``: view scores averaged for the label; ``min_score``: a mask whose
    best label score is lower is an unknown object; ``fixture_min_score``: the same for a fixture (a
    drawer pulled out of its base is part of the base's mask but not of its model); ``give_up``: a model
    whose best hypothesis after the global search scores less than ``give_up * min_score`` is not
    refined further; ``sigma0``/``sigma2``: the depth noise the tolerances assume;
    ``silhouette``/``max_outline``: refine targets on their outline rays (how many per side);
    ``refine``: the targets' refinement after the global search, "icp" (Open3D's point-to-plane ICP) or
    "gauss-newton" (the constrained fit to the model's distance field), before the projective step."""

    width: int = 640
    height: int = 480
    objects: tuple[str, ...] = tuple(MODELS)
    workspace: tuple[float, float, float, float, float] = (0.15, 0.80, -0.55, 0.55, 0.55)
    table_clearance: float = 0.006
    depth_edge: float = 0.03
    min_pixels: int = 40
    min_unknown_pixels: int = 150
    max_points: int = 800
    voxel: float = 0.002
    n_yaw: int = 12
    top_k: int = 10
    min_score: float = 0.7
    fixture_min_score: float = 0.55
    give_up: float = 0.5
    sigma0: float = 0.001
    sigma2: float = 0.002
    silhouette: bool = True
    max_outline: int = 80
    refine: str = "icp"

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ConfigError(f"image size must be at least 16x16, got {self.width}x{self.height}")
        unknown = [o for o in self.objects if o not in MODELS]
        if unknown:
            raise ConfigError(f"unknown object labels {unknown}; valid labels: {', '.join(MODELS)}")
        if len(self.workspace) != 5 or not np.all(np.isfinite(np.asarray(self.workspace, float))):
            raise ConfigError(f"workspace must be 5 finite numbers (xmin, xmax, ymin, ymax, zmax), got {self.workspace}")
        x0, x1, y0, y1, z1 = self.workspace
        if not (x0 < x1 and y0 < y1 and z1 > self.table_clearance):
            raise ConfigError(f"workspace must be (xmin < xmax, ymin < ymax, zmax > clearance), got {self.workspace}")
        if not (0.0 < self.min_score < 1.0 and 0.0 < self.fixture_min_score < 1.0):
            raise ConfigError(f"min_score and fixture_min_score must lie in (0, 1), got {self.min_score} and "
                              f"{self.fixture_min_score}")
        if self.refine not in REFINE_METHODS:
            raise ConfigError(f"refine must be one of {', '.join(REFINE_METHODS)}, got {self.refine!r}")
        if not 0.0 <= self.give_up <= 1.0:
            raise ConfigError(f"give_up must lie in [0, 1], got {self.give_up}")
        if self.top_k < 1 or self.n_yaw < 1 or self.min_pixels < 1 or self.max_points < 20 or self.max_outline < 5:
            raise ConfigError("top_k, n_yaw and min_pixels must be >= 1, max_points >= 20 and max_outline >= 5")
        if self.table_clearance <= 0 or self.depth_edge <= 0 or self.sigma0 < 0 or self.sigma2 < 0 or self.voxel < 0:
            raise ConfigError("table_clearance and depth_edge must be > 0, sigma0, sigma2 and voxel >= 0")
