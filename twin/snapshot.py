"""Render a look at the cell: the camera's colour view and its depth as a second image."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from twin.cell import Cell, CellConfig

__all__ = ["save_snapshot", "depth_to_rgb"]


def depth_to_rgb(depth: np.ndarray, near: float = 0.3, far: float = 1.6) -> np.ndarray:
    """Depth in metres to a turbo-coloured uint8 image; no return (0) is black."""
    from matplotlib import colormaps

    d = np.clip((depth - near) / (far - near), 0.0, 1.0)
    rgb = (colormaps["turbo"](1.0 - d)[..., :3] * 255).astype(np.uint8)
    rgb[depth <= 0] = 0
    return rgb


def save_snapshot(output: str | Path, task: str, obstacle: str | None, motion: str, seed: int,
                  width: int = 640, height: int = 480, steps: int = 0) -> tuple[Path, Path]:
    """Write ``output`` (colour) and ``<stem>_depth.png`` beside it; returns both paths."""
    from PIL import Image

    cell = Cell(CellConfig(task=task, obstacle=obstacle, motion=motion, render=True, width=width, height=height))
    state = cell.reset(seed)
    for _ in range(steps):
        state = cell.step(state.qpos, True)
    frame = cell.render()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    depth_path = output.with_name(f"{output.stem}_depth{output.suffix or '.png'}")
    Image.fromarray(frame.color).save(output)
    Image.fromarray(depth_to_rgb(frame.depth)).save(depth_path)
    return output, depth_path
