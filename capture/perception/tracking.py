"""The obstacle tracked from its last fit (``_track_obstacle``): the masks and the plate fit on the image
window around that fit alone, the latency path's first result; None where the window does not show
it there, and the whole frame decides."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import numpy as np

from capture.perception.camera import CameraFrame
from capture.perception.config import PerceptionConfig
from capture.perception.fitting import _detections, _Fitting, _one_per_label
from capture.perception.masks import _box_windows, _masks
from capture.perception.models import MODELS
from capture.perception.results import PerceptionResult

__all__ = ["TRACK_MARGIN", "TRACK_JUMP"]


TRACK_MARGIN = 0.04  # m the obstacle's box grows by for the window searched in the next frame (it moves <= 1 cm)
TRACK_JUMP = 0.02  # m: a tracked fit farther than this from the prior is not trusted; the whole frame decides


def _track_obstacle(frame: CameraFrame, config: PerceptionConfig, exclude_boxes,
                    prior: Mapping[str, np.ndarray]) -> PerceptionResult | None:
    """The obstacle near its prior fit: the masks and the plate fit on the image window that its box, grown
    by ``TRACK_MARGIN``, projects to (a tenth of the frame or so), with its own model only: 3-5 ms, where
    the whole frame's white masks take about 10 (the latency path waits for it). None without an obstacle
    in ``prior``, or when the window does not show it where it was: then the whole frame decides."""
    tracked = [(label, np.asarray(theta, float)) for label, theta in prior.items()
               if label in config.objects and MODELS[label].kind == "obstacle"]
    if len(tracked) != 1:
        return None
    label, theta = tracked[0]
    model = MODELS[label]
    k, pose = np.asarray(frame.intrinsics, float), np.asarray(frame.camera_pose, float)
    hgt, wid = np.shape(frame.depth)
    window, = _box_windows(model.pose_matrix(theta), np.asarray(model.parts[0].size, float) + TRACK_MARGIN, pose, k,
                           hgt, wid)
    if window is None:
        return None
    scene = _masks(frame, config, exclude_boxes, window)
    if isinstance(scene, str):
        return None
    work = _Fitting(scene, _looking_for(config, label), {})
    work.fit_class("white")
    found = _one_per_label(work.found)[0]
    if not found or np.linalg.norm(found[0][1][:2] - theta[:2]) > TRACK_JUMP:
        return None
    return PerceptionResult(_detections(found), [], None)


@functools.lru_cache(maxsize=16)
def _looking_for(config: PerceptionConfig, *labels: str) -> PerceptionConfig:
    return dataclasses.replace(config, objects=labels)
