"""Objects no model knows, for the unknown-object halt: what they are, how one is put into a cell, and
where in the workspace one may stand. Perception's evaluation and the plant both use them. SAPIEN is
imported only to build one, so the CLI reads the kinds without loading the twin."""

from __future__ import annotations

import numpy as np

from twincell.errors import ConfigError

__all__ = ["FOREIGN_KINDS", "add_foreign_object", "place_foreign"]


FOREIGN_KINDS = {  # name: (shape, size, colour): things no model knows; the red ones share the cube's colour
    "sphere": ("sphere", 0.025, (0.2, 0.8, 0.25)),
    "box": ("box", (0.02, 0.02, 0.05), (0.55, 0.2, 0.7)),
    "red-sphere": ("sphere", 0.02, (0.85, 0.15, 0.10)),
    "red-box": ("box", (0.015, 0.015, 0.04), (0.85, 0.15, 0.10)),
}


def add_foreign_object(cell, kind: str, xy, name: str = "foreign", collision: bool = False):
    """Put an object no model knows into the cell, resting on the table at ``xy`` (see ``FOREIGN_KINDS``):
    a kinematic body, seen where the cell renders; ``collision`` also gives it its shape in the physics
    (the arm can hit it)."""
    import sapien  # noqa: PLC0415

    from twin.build import BOX_MESH  # noqa: PLC0415

    if kind not in FOREIGN_KINDS:
        raise ConfigError(f"foreign object kind must be one of {', '.join(FOREIGN_KINDS)}, got {kind!r}")
    shape, size, color = FOREIGN_KINDS[kind]
    render = cell.config.render
    material = sapien.render.RenderMaterial(base_color=[*color, 1.0]) if render else None
    b = cell.scene.create_actor_builder()
    if shape == "sphere":
        if render:
            b.add_sphere_visual(radius=size, material=material)
        if collision:
            b.add_sphere_collision(radius=size)
        z = size
    else:
        if render:
            b.add_box_visual(half_size=list(size), material=material)
        if collision:  # a convex hull: it may touch the robot's or a part's box (twin.build.BOX_MESH)
            b.add_convex_collision_from_file(BOX_MESH, scale=list(size))
        z = size[2]
    entity = b.build_kinematic(name=name)
    entity.set_pose(sapien.Pose([float(xy[0]), float(xy[1]), z]))
    return entity


def place_foreign(rng: np.random.Generator, target_xy, keep_clear=(), tries: int = 200) -> np.ndarray:
    """A place (x, y) in the workspace for a foreign object, drawn from ``rng``: 10 cm or more from the
    target, 8 cm or more off the camera's line of sight to it, and 10 cm or more off each segment
    ((x, y), (x, y)) in ``keep_clear`` (the arm's path); the last draw when ``tries`` draws found none."""
    from twin.cell import CAMERA_EYE  # noqa: PLC0415 (sapien: only when a place is drawn)

    target_xy, eye_xy = np.asarray(target_xy, float), np.asarray(CAMERA_EYE[:2], float)
    for _ in range(tries):
        xy = np.array([rng.uniform(0.30, 0.50), rng.uniform(-0.25, 0.25)])
        if (np.linalg.norm(xy - target_xy) > 0.10 and _off_line(xy, eye_xy, target_xy) > 0.08
                and all(_off_line(xy, np.asarray(a, float), np.asarray(b, float)) > 0.10 for a, b in keep_clear)):
            break
    return xy


def _off_line(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance of point p from the segment a-b (2-D)."""
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))
