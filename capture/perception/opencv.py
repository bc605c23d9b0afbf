"""OpenCV for perception, pinned on load: every perception module takes ``cv2`` from here, so that
whichever of them loads it first also pins it (baseline code paths, one thread:
``twincell.numerics.pin_opencv``) before anything uses it."""

from __future__ import annotations

import cv2

from twincell import numerics

numerics.pin_opencv(cv2)  # the same code paths on every CPU (twincell.numerics)

__all__ = ["cv2"]
