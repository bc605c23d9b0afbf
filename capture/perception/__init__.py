"""Perception: camera sources, OpenCV masks and model-based 6D poses of the cell's known objects.

``perceive(frame, config)`` is the pure core (no bus, no clock), and ``perceive_stages`` the same with the
obstacle's result ahead of the rest; ``evaluate`` measures it against the twin's ground truth;
``add_perceive_parser`` gives the ``twincell perceive`` verb.
"""

from capture.perception.camera import (CameraFrame, CameraSource, DepthNoise, RealSenseSource, SapienCameraSource,
                                       apply_depth_noise, realsense_available, realsense_to_frame)
from capture.perception.config import PerceptionConfig
from capture.perception.core import perceive, perceive_stages
from capture.perception.models import MODELS, OBSTACLE_LABELS, TARGET_LABELS
from capture.perception.results import Detection, PerceptionResult, UnknownObject

__all__ = ["CameraFrame", "CameraSource", "DepthNoise", "RealSenseSource", "SapienCameraSource", "apply_depth_noise",
           "realsense_available", "realsense_to_frame", "Detection", "PerceptionConfig", "PerceptionResult",
           "UnknownObject", "perceive", "perceive_stages", "MODELS", "OBSTACLE_LABELS", "TARGET_LABELS"]
