"""Small builders for the cell's actors: one place that decides materials, colours and visibility."""

from __future__ import annotations

import numpy as np
import sapien

__all__ = ["Materials", "add_box", "add_cylinder", "pose_matrix", "matrix_pose"]


class Materials:
    """Physical materials of the cell, created once per scene."""

    def __init__(self) -> None:
        self.grip = sapien.physx.PhysxMaterial(1.5, 1.2, 0.0)   # fingers and graspable objects
        self.table = sapien.physx.PhysxMaterial(0.6, 0.5, 0.0)
        self.smooth = sapien.physx.PhysxMaterial(0.3, 0.2, 0.0)


def _visual_material(color) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=[*color, 1.0], roughness=0.6, metallic=0.0)


def add_box(builder, half, color, visual: bool, material=None, pose: sapien.Pose | None = None,
            collision: bool = True) -> None:
    pose = pose or sapien.Pose()
    if collision:
        builder.add_box_collision(pose, half_size=list(half), material=material)
    if visual:
        builder.add_box_visual(pose, half_size=list(half), material=_visual_material(color))


def add_cylinder(builder, radius, half_length, color, visual: bool, material=None,
                 pose: sapien.Pose | None = None) -> None:
    """A cylinder along the pose's x axis (SAPIEN's convention)."""
    pose = pose or sapien.Pose()
    builder.add_cylinder_collision(pose, radius=radius, half_length=half_length, material=material)
    if visual:
        builder.add_cylinder_visual(pose, radius=radius, half_length=half_length, material=_visual_material(color))


def pose_matrix(pose: sapien.Pose) -> np.ndarray:
    return np.asarray(pose.to_transformation_matrix(), dtype=float)


def matrix_pose(m: np.ndarray) -> sapien.Pose:
    return sapien.Pose(np.asarray(m, dtype=np.float32))
