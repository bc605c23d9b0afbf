"""Stage 1 of ``perceive``: from the depth image, what stands above the table in the workspace minus the
excluded boxes (the robot's links), on the smallest image crop that holds it, with its OpenCV colour
classes and depth edges (``_masks``, giving a ``_Scene``); and the image window a box projects to."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture.perception.camera import CameraFrame
from capture.perception.config import PerceptionConfig
from capture.perception.opencv import cv2
from capture.perception.views import Views

__all__ = ["COLOR_CLASSES", "CLASS_ID", "color_classes"]


COLOR_CLASSES = ("other", "red", "yellow", "blue", "brown", "dark", "white")
CLASS_ID = {name: i for i, name in enumerate(COLOR_CLASSES)}


_HSV_RANGES = (  # (class, lower HSV, upper HSV), OpenCV's H in [0, 180); later rows win
    ("red", (0, 100, 60), (8, 255, 255)),
    ("red", (170, 100, 60), (179, 255, 255)),
    ("yellow", (19, 110, 80), (34, 255, 255)),
    ("blue", (95, 115, 60), (125, 255, 255)),
    ("brown", (10, 35, 70), (19, 149, 255)),
    ("dark", (0, 0, 0), (179, 49, 149)),
    ("white", (0, 0, 150), (179, 49, 255)),
)


def color_classes(color: np.ndarray) -> np.ndarray:
    """Per-pixel colour class id (index into ``COLOR_CLASSES``) from HSV thresholds; 0 = other."""
    hsv = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2HSV)
    out = np.zeros(hsv.shape[:2], np.uint8)
    for name, lo, hi in _HSV_RANGES:
        out[cv2.inRange(hsv, lo, hi).view(bool)] = CLASS_ID[name]
    return out


_RAY_CACHE: dict[bytes, tuple[np.ndarray, tuple]] = {}


def _world_rays(k: np.ndarray, pose: np.ndarray, hgt: int, wid: int) -> tuple[np.ndarray, tuple]:
    """(H,W,3) float32 world directions of the pixels' rays, scaled so that depth times ray is the offset,
    and the same as three contiguous (H,W) planes.
    Cached per camera (a small, bounded cache of derived constants: the result does not depend on it)."""
    key = k.tobytes() + pose[:3, :3].tobytes() + bytes([hgt % 256, hgt // 256, wid % 256, wid // 256])
    rays = _RAY_CACHE.get(key)
    if rays is None:
        u, v = np.meshgrid(np.arange(wid, dtype=np.float64), np.arange(hgt, dtype=np.float64))
        cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], axis=-1)
        rays = (cam @ pose[:3, :3].T).astype(np.float32)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = rays = (rays, tuple(np.ascontiguousarray(rays[..., i]) for i in range(3)))
    return rays


_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)


def _box_windows(box_poses: np.ndarray, halves: np.ndarray, pose: np.ndarray, k: np.ndarray, hgt: int,
                 wid: int) -> list[tuple[int, int, int, int] | None]:
    """The image rectangle (u0, v0, u1, v1) that each (pose 4x4, half extents) box projects to, a pixel
    more each way: the whole image when it reaches behind the camera, None when it is out of view.
    All boxes in one batch: the robot's 16 go through this on every frame."""
    box_poses, halves = np.asarray(box_poses, float).reshape(-1, 4, 4), np.asarray(halves, float).reshape(-1, 3)
    corners = box_poses[:, None, :3, 3] + np.einsum("nsj,nij->nsi", _BOX_SIGNS[None] * halves[:, None], box_poses[:, :3, :3])
    pc = (corners - pose[:3, 3]) @ pose[:3, :3]
    behind = (pc[..., 2] <= 1e-3).any(axis=1)
    z = np.where(pc[..., 2] > 1e-3, pc[..., 2], 1.0)
    u = k[0, 0] * pc[..., 0] / z + k[0, 2]
    v = k[1, 1] * pc[..., 1] / z + k[1, 2]
    x0 = np.maximum(np.floor(u.min(axis=1)).astype(int) - 1, 0)
    x1 = np.minimum(np.ceil(u.max(axis=1)).astype(int) + 2, wid)
    y0 = np.maximum(np.floor(v.min(axis=1)).astype(int) - 1, 0)
    y1 = np.minimum(np.ceil(v.max(axis=1)).astype(int) + 2, hgt)
    return [(0, 0, wid, hgt) if b else (int(a), int(c), int(e), int(f)) if a < e and c < f else None
            for b, a, c, e, f in zip(behind, x0, y0, x1, y1)]


def _exclude(keep: np.ndarray, depth: np.ndarray, pose: np.ndarray, k: np.ndarray, boxes) -> np.ndarray:
    """Pixels of ``keep`` whose world point lies inside one of the (pose 4x4, half extents) boxes. Each box
    is tested on the image rectangle its corners project to: a pixel's point in the box's frame is an affine
    function of its depth and of (u, v), so the test is a few operations on that rectangle."""
    hgt, wid = keep.shape
    eye, r_wc = pose[:3, 3], pose[:3, :3]
    inside = np.zeros((hgt, wid), bool)
    boxes = [(np.asarray(box_pose, float), np.asarray(half, float)) for box_pose, half in boxes]
    rects = _box_windows(np.array([b for b, _ in boxes]), np.array([h for _, h in boxes]), pose, k, hgt, wid)
    for (box_pose, half), rect in zip(boxes, rects):
        if rect is None:
            continue
        x0, y0, x1, y1 = rect
        sub = keep[y0:y1, x0:x1]
        if not sub.any():
            continue
        # q = R_b^T (eye + d * R_c [(u - cx)/fx, (v - cy)/fy, 1] - c_b) = a + d * (m0 xu + m1 yv + m2)
        m = (box_pose[:3, :3].T @ r_wc).astype(np.float32)
        a = box_pose[:3, :3].T @ (eye - box_pose[:3, 3])
        xu = ((np.arange(x0, x1) - k[0, 2]) / k[0, 0]).astype(np.float32)[None, :]
        yv = ((np.arange(y0, y1) - k[1, 2]) / k[1, 1]).astype(np.float32)[:, None]
        d = depth[y0:y1, x0:x1]
        hit = sub.copy()
        for i in range(3):
            qi = d * (m[i, 0] * xu + (m[i, 1] * yv + m[i, 2])) + np.float32(a[i])
            hit &= np.abs(qi) <= half[i]
        inside[y0:y1, x0:x1] |= hit
    return inside


def _edges(depth: np.ndarray, valid: np.ndarray, jump: float) -> np.ndarray:
    """Pixels next to a depth jump larger than ``jump``; a dropout between two surfaces takes its farthest
    neighbour's depth, so that the gap is an edge too."""
    filled = np.where(valid, depth, cv2.dilate(depth, np.ones((3, 3), np.uint8)))
    known = filled > 0
    jx = (np.abs(filled[:, 1:] - filled[:, :-1]) > jump) & known[:, 1:] & known[:, :-1]
    jy = (np.abs(filled[1:] - filled[:-1]) > jump) & known[1:] & known[:-1]
    edge = np.zeros(depth.shape, bool)
    edge[:, 1:] |= jx
    edge[:, :-1] |= jx
    edge[1:, :] |= jy
    edge[:-1, :] |= jy
    return edge


@dataclass
class _Scene:
    """The masking stage's output, cropped to the region of interest (``roi``: x0, y0 of the crop in the
    image): depth, validity, above-table pixels, rays; and the full-frame images the scorer reads."""

    roi: tuple[int, int]
    depth: np.ndarray
    valid: np.ndarray
    keep: np.ndarray
    candidate: np.ndarray
    classes: np.ndarray
    rays: np.ndarray
    views: Views


def _masks(frame: CameraFrame, config: PerceptionConfig, exclude_boxes,
           window: tuple[int, int, int, int] | None = None) -> _Scene | str:
    """Stage 1: what stands on the table in the workspace (minus the excluded boxes), its colour classes and
    its depth edges, on the smallest image crop that holds it. ``window`` (u0, v0, u1, v1): only those
    pixels are looked at (the others are no return: what is fitted there reads none of them). A string
    says why there is nothing."""
    hgt, wid = np.shape(frame.depth)
    u0, v0, u1, v1 = window if window is not None else (0, 0, wid, hgt)
    win = (slice(v0, v1), slice(u0, u1))
    d = np.array(frame.depth[win], dtype=np.float32)  # a copy: the frame is not modified
    ok = (d > 0) & (d < np.inf)  # NaN, inf and negative depths are no return
    d[~ok] = 0.0
    if window is None:
        depth, valid = d, ok
    else:  # the pixels outside the window are no return
        depth, valid = np.zeros((hgt, wid), np.float32), np.zeros((hgt, wid), bool)
        depth[win], valid[win] = d, ok
    if not ok.any():
        return "depth frame has no valid return"
    k, pose = np.asarray(frame.intrinsics, float), np.asarray(frame.camera_pose, float)
    rays, planes = _world_rays(k, pose, hgt, wid)
    x0, x1, y0, y1, z1 = config.workspace
    eye = pose[:3, 3].astype(np.float32)
    wz = d * planes[2][win] + eye[2]
    inside = ok & (wz > config.table_clearance) & (wz < z1)
    wx = d * planes[0][win] + eye[0]
    inside &= (wx > x0) & (wx < x1)
    wy = d * planes[1][win] + eye[1]
    inside &= (wy > y0) & (wy < y1)
    if window is None:
        keep = inside
    else:
        keep = np.zeros((hgt, wid), bool)
        keep[win] = inside
    hidden = _exclude(keep, depth, pose, k, exclude_boxes) if exclude_boxes else None
    if hidden is not None:
        keep &= ~hidden
    rows, cols = np.nonzero(keep.any(axis=1))[0], np.nonzero(keep.any(axis=0))[0]
    if not len(rows):
        return "no object found"
    pad = 3
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, hgt)
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, wid)
    crop = (slice(r0, r1), slice(c0, c1))
    dc, vc, kc = depth[crop], valid[crop], keep[crop]
    above = kc.view(np.uint8)
    blocked = (vc & ~kc).view(np.uint8)
    # Dropouts inside an object: close small holes, but never over pixels known to be table or excluded.
    above = cv2.morphologyEx(above, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) & (1 - blocked)
    candidate = above.astype(bool) & ~_edges(dc, vc, config.depth_edge)
    classes = np.zeros((hgt, wid), np.uint8)  # 'other' outside the crop: nothing stands there
    classes[crop] = color_classes(np.asarray(frame.color)[crop])
    hidden_wide = None
    if hidden is not None and hidden[crop].any():
        hidden_wide = np.zeros((hgt, wid), bool)
        hidden_wide[crop] = cv2.dilate(hidden[crop].view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
    views = Views(depth, classes, CLASS_ID, k, pose, config.sigma0, config.sigma2, hidden_wide)
    return _Scene((c0, r0), dc, vc, kc, candidate, classes[crop], rays[crop], views)
