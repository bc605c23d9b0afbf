"""Small builders for the cell's actors: one place that decides materials, colours and visibility."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import sapien

__all__ = ["BOX_MESH", "Materials", "add_box", "add_cylinder", "hull_boxes", "pose_matrix", "matrix_pose"]


# Where a box must never meet another box primitive (the robot's links, the obstacle, foreign objects),
# it collides as the convex hull of its 8 corners. PhysX's contact generation for a box against a box
# (pcmContactBoxBox) clips edges with the CPU's approximate reciprocal (rcpps), whose last bits differ
# between Intel, AMD and an emulator: a grasp then re-simulates to other bits on another machine.
# Against a convex hull it goes through GJK, exact SSE2 (docs/determinism.md). The task's parts and
# fixtures keep the box primitive, so they rest and slide on the table (a plane) as before: as a hull,
# the pushed cube yawed off its line (cube_push lost 2% of its episodes, against 1.5% this way).
BOX_MESH = str(Path(__file__).with_name("meshes") / "box.obj")


class Materials:
    """Physical materials of the cell, created once per scene."""

    def __init__(self) -> None:
        self.grip = sapien.physx.PhysxMaterial(1.5, 1.2, 0.0)   # fingers and graspable objects
        self.table = sapien.physx.PhysxMaterial(0.6, 0.5, 0.0)
        self.smooth = sapien.physx.PhysxMaterial(0.3, 0.2, 0.0)


def _visual_material(color) -> sapien.render.RenderMaterial:
    return sapien.render.RenderMaterial(base_color=[*color, 1.0], roughness=0.6, metallic=0.0)


def add_box(builder, half, color, visual: bool, material=None, pose: sapien.Pose | None = None,
            collision: bool = True, hull: bool = False) -> None:
    """A box; ``hull``: it collides as a convex hull, for a body that may touch another box (``BOX_MESH``)."""
    pose = pose or sapien.Pose()
    if collision and hull:
        builder.add_convex_collision_from_file(BOX_MESH, pose, scale=list(half), material=material)
    elif collision:
        builder.add_box_collision(pose, half_size=list(half), material=material)
    if visual:
        builder.add_box_visual(pose, half_size=list(half), material=_visual_material(color))


def hull_boxes(collision_records) -> None:
    """A builder's box shapes collide as convex hulls instead (see ``BOX_MESH``); a box record's scale is
    its half size, as the hull's."""
    for record in collision_records:
        if record.type == "box":
            record.type, record.filename = "convex_mesh", BOX_MESH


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
