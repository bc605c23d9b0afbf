"""The thin obstacle, a plate, from what the camera sees of it: the top face's height and the outline's
rectangle in the table plane (``plate_view``, shared by every plate model tried on one mask), and a
plate model's pose on that (``fit_plate``), refitted where the image border cuts the plate at a slant."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from capture.perception.models import ObjectModel, rot_z
from capture.perception.opencv import cv2
from capture.perception.views import Views

__all__ = ["PlateView", "plate_view", "fit_plate"]


SIDE_FACE = 1.0  # share of the visible side face that the outline of a thin plate carries


@dataclass(frozen=True)
class PlateView:
    """What the camera sees of a thin horizontal plate, shared by every plate model tried on one mask: the
    top face's height, the outline's rectangle in the table plane (centre, axes ``r``, yaw, the outline's
    points in its frame and their pixels), the camera's place in that frame, which outline pixels lie on
    the image border or next to an excluded body."""

    z_top: float
    centre: np.ndarray
    r: np.ndarray
    yaw: float
    local: np.ndarray
    eye_local: np.ndarray
    height: float
    at_border: np.ndarray
    off_image: np.ndarray  # the outline pixels on the image border (of those ``at_border``)


def plate_view(pixels_uv: np.ndarray, points: np.ndarray, views: Views, min_height: float = 0.05) -> PlateView | None:
    """The plate evidence of a mask: a robust horizontal plane through its points for the height, each
    outline pixel's ray (``pixels_uv``: the mask's border pixels) cut with that plane, the minimum-area
    rectangle of those cuts. None when the points are not a horizontal plate high enough above the table."""
    if len(points) < 30 or len(pixels_uv) < 8:
        return None
    z_top = float(np.median(points[:, 2]))
    near = np.abs(points[:, 2] - z_top) < 0.01
    if near.mean() < 0.7:
        return None
    top = points[near]
    normal = np.linalg.svd(top - top.mean(axis=0), full_matrices=False)[2][2]
    if abs(normal[2]) < 0.97:
        return None
    z_top = float(np.percentile(top[:, 2], 50))
    if z_top < min_height:
        return None
    k_inv = np.linalg.inv(views.k)
    rays = np.column_stack([pixels_uv, np.ones(len(pixels_uv))]) @ (views.pose[:3, :3] @ k_inv).T
    t = (z_top - views.eye[2]) / np.where(np.abs(rays[:, 2]) > 1e-9, rays[:, 2], -1e-9)
    xy = (views.eye[None, :] + rays * t[:, None])[:, :2]
    ok = (t > 0) & np.isfinite(t)
    xy, uv = xy[ok], pixels_uv[ok]
    if len(xy) < 8:
        return None
    (cx, cy), _, angle = cv2.minAreaRect(xy.astype(np.float32))
    yaw = math.radians(angle)
    r = rot_z(yaw)[:2, :2]
    centre = np.array([cx, cy])
    hgt, wid = views.depth.shape
    off_image = (uv[:, 0] <= 1) | (uv[:, 0] >= wid - 2) | (uv[:, 1] <= 1) | (uv[:, 1] >= hgt - 2)
    at_border = off_image.copy()
    if views.hidden is not None:
        at_border |= views.hidden[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    return PlateView(z_top, centre, r, yaw, (xy - centre) @ r, (views.eye[:2] - centre) @ r,
                     float(views.eye[2] - z_top), at_border, off_image)


_CUT_EDGE_POINTS = 64  # outline pixels a cut plate's rectangle is fitted to
_CUT_MISFIT = 0.002  # m: the first estimate's median distance to those pixels beyond which it is refitted


def _rectangle_distance(points: np.ndarray, half: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance of each point (N,2) to the outline of the rectangle of half sides ``half`` at
    p = (x, y, yaw)."""
    c, s = math.cos(p[2]), math.sin(p[2])
    dx, dy = points[:, 0] - p[0], points[:, 1] - p[1]
    qx, qy = np.abs(dx * c + dy * s), np.abs(dy * c - dx * s)
    inside = (qx <= half[0]) & (qy <= half[1])
    beyond = np.hypot(np.maximum(qx - half[0], 0.0), np.maximum(qy - half[1], 0.0))
    return np.where(inside, np.minimum(half[0] - qx, half[1] - qy), beyond)


def _fit_cut_rectangle(view: PlateView, half: np.ndarray, centre: np.ndarray, yaw: float,
                       ) -> tuple[np.ndarray, float]:
    """A plate cut by the image border at a slant: its outline's bounding rectangle is not the plate's, so
    the model's rectangle (its own size) is fitted to the outline pixels on the plate's real edges alone,
    from the first estimate (SciPy's trust-region least squares, soft L1 at 3 mm: a corner of the side
    face may stand out). Only where the first estimate misses those pixels (a cut along a side it gets
    right, side faces corrected): about a millisecond, on the frames where the plate leaves the image."""
    real = np.flatnonzero(~view.at_border)
    if len(real) < 8:
        return centre, yaw
    real = real[np.linspace(0, len(real) - 1, min(len(real), _CUT_EDGE_POINTS)).astype(int)]  # spread along it
    edge = view.centre + view.local[real] @ view.r.T
    first = np.array([centre[0], centre[1], yaw])
    if np.median(_rectangle_distance(edge, half, first)) <= _CUT_MISFIT:
        return centre, yaw  # cut along a side: the first estimate (side faces corrected) holds
    fit = least_squares(lambda p: _rectangle_distance(edge, half, p), first,
                        loss="soft_l1", f_scale=0.003, x_scale=np.array([0.01, 0.01, 0.1]), max_nfev=30)
    return fit.x[:2].copy(), float(fit.x[2])


def fit_plate(model: ObjectModel, view: PlateView | None) -> tuple[np.ndarray, float, float] | None:
    """A plate model on a mask's plate evidence: the outline's rectangle (corrected for the visible side
    faces; a side cut by the image border or an excluded body extended to the model's length) for x, y and
    yaw. Returns (parameters (x, y, z, yaw, 0), size agreement in (0, 1]: how little of the model lies
    beyond the seen outline, that unseen length in metres) or None."""
    if view is None:
        return None
    thickness = 2 * model.parts[0].size[2]
    local = view.local
    lo, hi = local.min(axis=0), local.max(axis=0)
    # A side cut by the image border, or by the robot in front, is not the plate's edge: the plate goes on.
    cut = np.zeros((2, 2), bool)  # [axis, (lo, hi)], judged on the outline's own extremes
    for axis in range(2):
        for side, edge in ((0, lo[axis]), (1, hi[axis])):
            on_side = np.abs(local[:, axis] - edge) < 0.004
            cut[axis, side] = on_side.any() and view.at_border[on_side].mean() > 0.3
    for axis in range(2):  # a visible side face stretches the outline toward the camera
        if view.eye_local[axis] < lo[axis]:
            lo[axis] += (lo[axis] - view.eye_local[axis]) * thickness / (view.height + thickness) * SIDE_FACE
        elif view.eye_local[axis] > hi[axis]:
            hi[axis] -= (view.eye_local[axis] - hi[axis]) * thickness / (view.height + thickness) * SIDE_FACE
    half = np.asarray(model.parts[0].size[:2])
    seen = hi - lo  # the outline's extent, before any cut side is extended
    best = None
    for swap in (False, True):  # which outline axis carries the model's x side
        length = 2 * (half[::-1] if swap else half)
        a, b = lo.copy(), hi.copy()
        for axis in range(2):
            if cut[axis, 0] and not cut[axis, 1]:
                a[axis] = min(a[axis], b[axis] - length[axis])
            elif cut[axis, 1] and not cut[axis, 0]:
                b[axis] = max(b[axis], a[axis] + length[axis])
        size = b - a
        mismatch = float(np.abs(size - length).sum())
        if best is None or mismatch < best[0]:
            best = (mismatch, swap, a, b, length)
    _, swap, lo, hi, length = best
    centre = view.centre + view.r @ ((lo + hi) / 2)
    yaw = view.yaw + (math.pi / 2 if swap else 0.0)  # the model's x side along the outline's second axis
    if cut.any() and view.off_image.mean() > 0.1:  # (a body in front cuts along its own straight outline)
        centre, yaw = _fit_cut_rectangle(view, half, centre, yaw)
    excess = float(np.maximum(length - seen - 0.005, 0.0).sum())  # model length the camera did not see
    return (np.array([centre[0], centre[1], view.z_top - thickness / 2, yaw, 0.0]), math.exp(-excess / 0.02),
            excess)
