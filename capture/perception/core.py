"""Perception as a pure function: one RGB-D frame in, labelled 6D poses out (no bus, no clock). This
module holds the entry points, ``perceive`` and ``perceive_stages``; each stage has a module of its own.

Stages (docs/perception.md has the method and the measured figures):
1. masks (``masks._masks``): world heights of the depth image; what stands above the table plane z=0 in
   the workspace, minus the excluded boxes (the robot's links, each tested on the image rectangle it
   projects to), on the smallest crop that holds it; colour classes (OpenCV HSV thresholds) and depth
   edges there; one mask per connected colour region.
2. cloud (``fitting._cloud``): each mask's points as an Open3D point cloud, thinned on a voxel grid.
3. registration (``hypotheses.fit_model``): a deterministic global search over a yaw grid (batched robust
   Gauss-Newton on the model's distance field, hypotheses scored against the view), Open3D point-to-plane
   ICP to the model's surface cloud from the best one, then for targets a projective refinement (each
   point along its own camera ray, plus the mask's outline rays); the thin obstacle from its top face
   and outline (``plate.fit_plate``).
4. labels (``hypotheses.label_score``): the mean of the top-10 view scores per model, the highest wins; a
   mask that no model scores ``min_score`` for is an unknown object.
Where the obstacle passes in front of an object, the object's pieces on either side of it are joined
into one mask, and the hidden part of the model counts neither for nor against it. The obstacle alone
comes first, tracked near its last fit where there is one (``tracking._track_obstacle``).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np

from capture.perception.camera import CameraFrame
from capture.perception.config import PerceptionConfig
from capture.perception.fitting import _detections, _Fitting, _one_per_label
from capture.perception.masks import COLOR_CLASSES, _masks, color_classes
from capture.perception.models import MODELS, OBSTACLE_LABELS
from capture.perception.opencv import cv2
from capture.perception.results import Detection, PerceptionResult, UnknownObject
from capture.perception.tracking import _track_obstacle

__all__ = ["PerceptionConfig", "Detection", "UnknownObject", "PerceptionResult", "perceive", "perceive_stages",
           "COLOR_CLASSES", "color_classes"]


def _check(frame: CameraFrame, config: PerceptionConfig) -> str | None:
    """Why a frame cannot be used, or None."""
    color, depth, k = getattr(frame, "color", None), getattr(frame, "depth", None), getattr(frame, "intrinsics", None)
    if not isinstance(color, np.ndarray) or not isinstance(depth, np.ndarray):
        return "frame has no colour or depth array"
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        return f"colour must be (H,W,3) uint8, got {color.dtype} {color.shape}"
    if depth.ndim != 2:
        return f"depth must be (H,W), got shape {depth.shape}"
    if color.shape[:2] != depth.shape:
        return f"colour {color.shape[1]}x{color.shape[0]} and depth {depth.shape[1]}x{depth.shape[0]} do not match"
    if depth.shape != (config.height, config.width):
        return f"frame is {depth.shape[1]}x{depth.shape[0]}, expected {config.width}x{config.height}"
    if not isinstance(k, np.ndarray) or k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        return "intrinsics must be a finite 3x3 matrix with positive focal lengths"
    pose = np.asarray(frame.camera_pose)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return "camera pose must be a finite 4x4 matrix"
    if not np.issubdtype(depth.dtype, np.floating):
        return f"depth must be float metres, got {depth.dtype}"
    return None


def perceive(frame: CameraFrame, config: PerceptionConfig = PerceptionConfig(),
             exclude_boxes=None, prior: Mapping[str, np.ndarray] | None = None) -> PerceptionResult:
    """Detect and localise the known objects of one frame. ``exclude_boxes``: (pose 4x4, half extents)
    pairs of known bodies to ignore, such as the robot's links (``evaluate.robot_boxes``); without them the
    arm's parts in the workspace are reported as unknown objects. ``prior``: label -> ``Detection.params``
    of the previous frame, to track those objects (their fit starts there instead of from the global
    search, which it falls back to when the tracked fit does not score ``min_score``); the result is a
    function of (frame, config, boxes, prior). Never raises on bad input: an unusable frame gives no
    detection and ``reason`` says why."""
    targets = {k: v for k, v in (prior or {}).items() if k not in OBSTACLE_LABELS}
    *_, result = perceive_stages(frame, config, exclude_boxes, targets)  # a tracked obstacle would go unused
    return result


def perceive_stages(frame: CameraFrame, config: PerceptionConfig = PerceptionConfig(),
                    exclude_boxes=None, prior: Mapping[str, np.ndarray] | None = None) -> Iterator[PerceptionResult]:
    """``perceive`` in two results, as soon as each is known: first the obstacle alone (its detection, no
    unknown objects: what a planner needs first to stay clear of it), then the whole frame, which is
    ``perceive``'s result. With the obstacle in ``prior`` (its last fit), the first is tracked: fitted on
    the image window around that fit alone (``TRACK_MARGIN``), 3-5 ms; without, or where the window does
    not show it, it is the whole frame's own obstacle, fitted first anyway (about 10 ms): where it passes
    in front of an object, the object's pieces either side of it are joined through its pixels. The
    whole frame's obstacle never rests on the prior. Always yields exactly two results; an unusable
    frame gives the same result with its ``reason`` twice."""
    why = _check(frame, config)
    if why is not None:
        yield from (PerceptionResult([], [], why),) * 2
        return
    stages, made = _perceive(frame, config, exclude_boxes, prior or {}), 0
    try:
        for result in stages:
            made += 1
            yield result
    except (np.linalg.LinAlgError, FloatingPointError, cv2.error) as exc:  # degenerate numerics: no result
        failed = PerceptionResult([], [], f"perception failed on this frame: {type(exc).__name__}: {exc}")
        yield from (failed,) * (2 - made)


def _perceive(frame: CameraFrame, config: PerceptionConfig, exclude_boxes,
              prior: Mapping[str, np.ndarray]) -> Iterator[PerceptionResult]:
    """Stages 1-4; yields the obstacle's result (tracked near its prior, or once the frame's white masks
    are fitted), then the frame's."""
    tracked = _track_obstacle(frame, config, exclude_boxes, prior)
    if tracked is not None:
        yield tracked
    scene = _masks(frame, config, exclude_boxes)
    if isinstance(scene, str):
        yield from (PerceptionResult([], [], scene),) * (1 if tracked is not None else 2)
        return
    work = _Fitting(scene, config, prior)
    # The obstacle (white) first: where it passes in front of an object, the object's visible pieces on
    # either side of it are joined through its pixels into one mask.
    work.fit_class("white")
    if tracked is None:
        obstacles = [f for f in _one_per_label(work.found)[0] if MODELS[f[0]].kind == "obstacle"]
        yield PerceptionResult(_detections(obstacles), [], None if obstacles else "no obstacle found")
    for cname in COLOR_CLASSES:
        if cname != "white":
            work.fit_class(cname)
    yield work.result()
