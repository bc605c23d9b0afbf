"""Perception as a pure function: one RGB-D frame in, labelled 6D poses out (no bus, no clock).

Stages (docs/perception.md has the method and the measured figures):
1. masks (``_masks``): world heights of the depth image; what stands above the table plane z=0 in the
   workspace, minus the excluded boxes (the robot's links, each tested on the image rectangle it
   projects to), on the smallest crop that holds it; colour classes (OpenCV HSV thresholds) and depth
   edges there; one mask per connected colour region.
2. cloud (``_cloud``): each mask's points as an Open3D point cloud, thinned on a voxel grid.
3. registration (``fit.fit_model``): a deterministic global search over a yaw grid (batched robust
   Gauss-Newton on the model's distance field, hypotheses scored against the view), Open3D point-to-plane
   ICP to the model's surface cloud from the best one, then for targets a projective refinement (each
   point along its own camera ray, plus the mask's outline rays); the thin obstacle from its top face
   and outline (``fit.fit_plate``).
4. labels (``fit.label_score``): the mean of the top-10 view scores per model, the highest wins; a mask
   that no model scores ``min_score`` for is an unknown object.
Where the obstacle passes in front of an object, the object's pieces on either side of it are joined
into one mask, and the hidden part of the model counts neither for nor against it.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np

from capture.perception.camera import CameraFrame
from capture.perception.fit import (Views, fit_model, fit_plate, label_score, model_sdf, plate_view, point_cloud, refine,
                                    refine_projective, view_scores)
from capture.perception.models import MODELS, OBSTACLE_LABELS, ObjectModel
from twincell import numerics
from twincell.errors import ConfigError

numerics.pin_opencv(cv2)  # the same code paths on every CPU (twincell.numerics)

__all__ = ["PerceptionConfig", "Detection", "UnknownObject", "PerceptionResult", "perceive", "perceive_stages",
           "COLOR_CLASSES", "color_classes"]

REFINE_METHODS = ("icp", "gauss-newton")
COLOR_CLASSES = ("other", "red", "yellow", "blue", "brown", "dark", "white")
CLASS_ID = {name: i for i, name in enumerate(COLOR_CLASSES)}
_KERNEL3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class PerceptionConfig:
    """Settings of ``perceive``. ``objects``: labels of the known models to look for (default all);
    ``workspace``: (xmin, xmax, ymin, ymax, zmax) of the world box that is searched; ``table_clearance``:
    height above z=0 below which a point is table; ``depth_edge``: a depth jump (m) between neighbouring
    pixels that separates masks; ``min_pixels``/``min_unknown_pixels``: smallest mask fitted / reported as
    unknown; ``voxel``: grid (m) on which a mask's cloud is thinned (0: not thinned); ``max_points``: at
    most this many points per mask are used by the fit; ``n_yaw``: yaw hypotheses of the global
    search per symmetry period; ``top_k``: view scores averaged for the label; ``min_score``: a mask whose
    best label score is lower is an unknown object; ``fixture_min_score``: the same for a fixture (a
    drawer pulled out of its base is part of the base's mask but not of its model); ``give_up``: a model
    whose best hypothesis after the global search scores less than ``give_up * min_score`` is not
    refined further; ``sigma0``/``sigma2``: the depth noise the tolerances assume;
    ``silhouette``/``max_outline``: refine targets on their outline rays (how many per side);
    ``refine``: the targets' refinement after the global search, "icp" (Open3D's point-to-plane ICP) or
    "gauss-newton" (the constrained fit to the model's distance field), before the projective step."""

    width: int = 640
    height: int = 480
    objects: tuple[str, ...] = tuple(MODELS)
    workspace: tuple[float, float, float, float, float] = (0.15, 0.80, -0.55, 0.55, 0.55)
    table_clearance: float = 0.006
    depth_edge: float = 0.03
    min_pixels: int = 40
    min_unknown_pixels: int = 150
    max_points: int = 800
    voxel: float = 0.002
    n_yaw: int = 12
    top_k: int = 10
    min_score: float = 0.7
    fixture_min_score: float = 0.55
    give_up: float = 0.5
    sigma0: float = 0.001
    sigma2: float = 0.002
    silhouette: bool = True
    max_outline: int = 80
    refine: str = "icp"

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16:
            raise ConfigError(f"image size must be at least 16x16, got {self.width}x{self.height}")
        unknown = [o for o in self.objects if o not in MODELS]
        if unknown:
            raise ConfigError(f"unknown object labels {unknown}; valid labels: {', '.join(MODELS)}")
        if len(self.workspace) != 5 or not np.all(np.isfinite(np.asarray(self.workspace, float))):
            raise ConfigError(f"workspace must be 5 finite numbers (xmin, xmax, ymin, ymax, zmax), got {self.workspace}")
        x0, x1, y0, y1, z1 = self.workspace
        if not (x0 < x1 and y0 < y1 and z1 > self.table_clearance):
            raise ConfigError(f"workspace must be (xmin < xmax, ymin < ymax, zmax > clearance), got {self.workspace}")
        if not (0.0 < self.min_score < 1.0 and 0.0 < self.fixture_min_score < 1.0):
            raise ConfigError(f"min_score and fixture_min_score must lie in (0, 1), got {self.min_score} and "
                              f"{self.fixture_min_score}")
        if self.refine not in REFINE_METHODS:
            raise ConfigError(f"refine must be one of {', '.join(REFINE_METHODS)}, got {self.refine!r}")
        if not 0.0 <= self.give_up <= 1.0:
            raise ConfigError(f"give_up must lie in [0, 1], got {self.give_up}")
        if self.top_k < 1 or self.n_yaw < 1 or self.min_pixels < 1 or self.max_points < 20 or self.max_outline < 5:
            raise ConfigError("top_k, n_yaw and min_pixels must be >= 1, max_points >= 20 and max_outline >= 5")
        if self.table_clearance <= 0 or self.depth_edge <= 0 or self.sigma0 < 0 or self.sigma2 < 0 or self.voxel < 0:
            raise ConfigError("table_clearance and depth_edge must be > 0, sigma0, sigma2 and voxel >= 0")


@dataclass(frozen=True)
class Detection:
    """A known object: its label, pose (4x4 world, in the twin's convention: what ``CellState.target_pose``
    or ``obstacle_pose`` says), label score, mask size, kind ("target", "obstacle" or "fixture") and the
    label score of every model that was tried on the mask; ``params``: the model's parameters of the fit
    (what ``perceive``'s ``prior`` takes to track the object into the next frame)."""

    label: str
    pose: np.ndarray
    score: float
    pixel_count: int
    kind: str = "target"
    scores: dict[str, float] = field(default_factory=dict)
    params: np.ndarray | None = None


@dataclass(frozen=True)
class UnknownObject:
    """Something in the workspace that no known model explains: median world point, extent (m) of its
    points, mask size, and the best of the models tried with its (too low) label score."""

    centroid: np.ndarray
    extent: np.ndarray
    pixel_count: int
    best_label: str | None
    best_score: float


@dataclass(frozen=True)
class PerceptionResult:
    """What ``perceive`` found: known objects (one per label at most), unknown objects, and why nothing
    was looked at (``reason``: a bad frame) or found."""

    detections: list[Detection]
    unknown: list[UnknownObject]
    reason: str | None = None

    def fits(self) -> dict[str, np.ndarray]:
        """label -> the fit's parameters of each detection: the ``prior`` that tracks them into the next frame."""
        return {d.label: d.params for d in self.detections if d.params is not None}

    def by_label(self, label: str) -> Detection | None:
        """The detection of ``label``, or None."""
        found = [d for d in self.detections if d.label == label]
        return max(found, key=lambda d: d.score) if found else None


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


def _cloud(points: np.ndarray, config: PerceptionConfig) -> tuple[np.ndarray, object]:
    """Stage 2: a mask's points as an Open3D cloud, thinned on a ``voxel`` grid (each voxel's points averaged)
    to at most ``max_points``, in a fixed shuffled order (the fits use leading subsets). Returns the points
    (N,3) and the cloud of the first 300 (ICP's source)."""
    cloud = point_cloud(points)
    if config.voxel > 0:
        cloud = cloud.voxel_down_sample(config.voxel)
    pts = np.asarray(cloud.points)
    order = np.random.default_rng(len(pts)).permutation(len(pts))[:config.max_points]
    pts = pts[order]
    return pts, point_cloud(pts[:300])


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


def _detections(found: list[tuple]) -> list[Detection]:
    return [Detection(label, MODELS[label].reported_pose(theta), score, npix, MODELS[label].kind, scores,
                      np.array(theta, float))
            for label, theta, score, npix, scores, _ in found]


class _Fitting:
    """Stages 2-4 over one frame's masks, a colour class at a time: what is found so far (``found``: label,
    parameters, score, pixels, all scores, (points, tolerances)), the masks no model explains, and the
    obstacle's pixels once it is found."""

    def __init__(self, scene: _Scene, config: PerceptionConfig, prior: Mapping[str, np.ndarray]) -> None:
        self.scene, self.config, self.prior = scene, config, prior
        self.models = [MODELS[name] for name in config.objects]
        self.found: list[tuple] = []
        self.rest: list[tuple] = []
        self.occluder = np.zeros(scene.keep.shape, np.uint8)

    def fit_class(self, cname: str) -> None:
        """Fit every connected mask of one colour class."""
        scene, config, occluder = self.scene, self.config, self.occluder
        cid = CLASS_ID[cname]
        mask = (scene.candidate & (scene.classes == cid)).view(np.uint8)
        if not mask.any():
            return
        bridged = mask | occluder if cname != "white" and occluder.any() else mask
        bx, by, bw, bh = cv2.boundingRect(bridged)  # the class's pixels: labelled on their own box
        count, labels, stats, _ = cv2.connectedComponentsWithStats(bridged[by:by + bh, bx:bx + bw], connectivity=8)
        stats[:, 0] += bx
        stats[:, 1] += by
        for comp in range(1, count):
            x, y, w, h = stats[comp, :4]
            if stats[comp, cv2.CC_STAT_AREA] < config.min_pixels:
                continue
            sub = (labels[y - by:y - by + h, x - bx:x - bx + w] == comp)
            if bridged is not mask:
                sub &= mask[y:y + h, x:x + w].view(bool)
            self._fit_mask(cname, sub, x, y)

    def _fit_mask(self, cname: str, sub: np.ndarray, x: int, y: int) -> None:
        """One mask (``sub`` on its bounding box at (x, y) in the crop): every model that could be it."""
        scene, config = self.scene, self.config
        views, pose = scene.views, scene.views.pose
        ox, oy = scene.roi
        pv, pu = np.nonzero(sub)
        npix = len(pv)
        if npix < config.min_pixels:
            return
        pv, pu = pv + y, pu + x
        has = scene.valid[pv, pu]
        pv_d, pu_d = pv[has], pu[has]
        if len(pv_d) < 20:
            return
        stride = int(np.sqrt(len(pv_d) / (3 * config.max_points))) if config.voxel > 0 else 0
        if stride > 1:  # a big mask: every stride-th pixel each way is still several per voxel
            on_grid = (pv_d % stride == 0) & (pu_d % stride == 0)
            pv_d, pu_d = pv_d[on_grid], pu_d[on_grid]
        pts = scene.depth[pv_d, pu_d, None].astype(np.float64) * scene.rays[pv_d, pu_d] + pose[:3, 3]
        sel, cloud = _cloud(pts, config)
        if len(sel) < 20:
            return
        tol = views.tol((sel - pose[:3, 3]) @ pose[:3, :3][:, 2])
        outline = False  # the outline's rays, made for the first target model tried (plates do without)
        scores: dict[str, float] = {}
        fits: dict[str, np.ndarray] = {}
        plates: dict[str, float] = {}  # unseen length of each plate model
        seg_lo, seg_hi = np.percentile(sel[:300], [3, 97], axis=0)
        plate = None
        for model in self.models:
            if cname not in model.colors or not _could_be(model, seg_lo, seg_hi):
                continue
            if model.kind == "obstacle":
                if plate is None:
                    m = sub.view(np.uint8)
                    border = m & (1 - cv2.erode(m, _KERNEL3, borderType=cv2.BORDER_CONSTANT, borderValue=0))
                    bv, bu = np.nonzero(border)
                    plate = plate_view(np.column_stack([bu + x + ox, bv + y + oy]).astype(float), sel, views)
                    if plate is None:
                        plate = False
                fit = fit_plate(model, plate or None)
                if fit is None:
                    continue
                theta, _, plates[model.label] = fit
                s = label_score(model, theta, [], sel[:300], tol[:300], views, config.top_k)
                fits[model.label], scores[model.label] = theta, s
            else:
                if outline is False:
                    outline = _outline(sub, (x, y), scene, config) if config.silhouette else None
                tracked = self.prior.get(model.label)
                if tracked is not None and not _within(tracked, seg_lo, seg_hi):
                    tracked = None
                for start in ((tracked, None) if tracked is not None else (None,)):
                    fits[model.label], scores[model.label] = _fit_and_score(model, sel, tol, views, outline, cloud,
                                                                            config, start)
                    if scores[model.label] >= _threshold(model, config):
                        break  # tracked (or found) well enough; else the global search decides
        _prefer_compact_plate(scores, plates)
        best = max(scores, key=scores.get) if scores else None
        if best is not None and scores[best] >= _threshold(MODELS[best], config):
            self.found.append((best, fits[best], scores[best], npix, scores, (sel, tol)))
            if MODELS[best].kind == "obstacle":
                self.occluder[pv, pu] = 1
                self.occluder = cv2.dilate(self.occluder, np.ones((5, 5), np.uint8))
        elif npix >= config.min_unknown_pixels:
            self.rest.append((sel, tol, npix, best, scores.get(best, 0.0) if best else 0.0))

    def result(self) -> PerceptionResult:
        """The frame's result from everything fitted: one detection per label, the unknown objects."""
        config = self.config
        found, duplicates = _one_per_label(self.found)
        rest = self.rest + [(sel, tol, npix, label, score) for label, _, score, npix, _, (sel, tol) in duplicates
                            if npix >= config.min_unknown_pixels]
        _mount_levers(found, self.scene.views)
        unknown: list[UnknownObject] = []
        for sel, tol, npix, best, best_score in rest:
            # A fragment that a detected object explains (a shaded side face, say) is part of it, not unknown.
            if any((np.abs(model_sdf(MODELS[label], sel[:300], theta[None])[0]) < tol[:300]).mean() > 0.6
                   for label, theta, *_ in found):
                continue
            unknown.append(UnknownObject(np.median(sel, axis=0), np.ptp(sel, axis=0), npix, best, best_score))
        detections = _detections(found)
        return PerceptionResult(detections, unknown, None if detections or unknown else "no object found")


def _threshold(model: ObjectModel, config: PerceptionConfig) -> float:
    """The label score a mask needs to be ``model``: a fixture's mask can hold what its model lacks."""
    return config.fixture_min_score if model.kind == "fixture" else config.min_score


def _within(theta: np.ndarray, seg_lo: np.ndarray, seg_hi: np.ndarray, margin: float = 0.03) -> bool:
    """A tracked object's previous place lies over this mask (in x, y, give or take ``margin``)."""
    return bool(np.all(theta[:2] >= seg_lo[:2] - margin) and np.all(theta[:2] <= seg_hi[:2] + margin))


def _fit_and_score(model: ObjectModel, sel: np.ndarray, tol: np.ndarray, views: Views, outline, cloud,
                   config: PerceptionConfig, start: np.ndarray | None) -> tuple[np.ndarray, float]:
    """One model's fit to one mask (``fit.fit_model``) and its label score (``fit.label_score`` times the
    outline's agreement; without a fit, the search's own scores say how far off it is)."""
    theta, hyp, agreement = fit_model(model, sel, tol, views, config.n_yaw, config.top_k, outline, cloud,
                                      give_up=config.give_up * config.min_score, method=config.refine, start=start)
    if agreement is None:
        return theta, float(np.sort(hyp)[::-1][:config.top_k].mean())
    return theta, label_score(model, theta, hyp, sel[:300], tol[:300], views, config.top_k) * agreement


def _prefer_compact_plate(scores: dict[str, float], unseen: dict[str, float], margin: float = 0.1) -> None:
    """Of the plate models that explain a mask about equally well (scores within ``margin`` of the best), the
    one that needs the least unseen length wins: where the robot hides part of a plate, a larger plate
    would fit the visible part as well as the right one. The others are scored just below it."""
    if len(unseen) < 2:
        return
    top = max(scores[k] for k in unseen)
    tied = [k for k in unseen if scores[k] >= top - margin]
    pick = min(tied, key=lambda k: (round(unseen[k], 3), -scores[k]))
    for k in tied:
        if k != pick and scores[k] >= scores[pick]:
            scores[k] = scores[pick] - 1e-3


def _could_be(model: ObjectModel, seg_lo: np.ndarray, seg_hi: np.ndarray, margin: float = 0.012) -> bool:
    """Cheap rejection before any fit: a mask higher or wider than the model can be is not that model."""
    reach = model.samples if "joint" in model.free else model.samples[:, :2]  # a lever sweeps its length
    radius = float(np.linalg.norm(reach, axis=1).max())
    if model.kind == "obstacle":
        return float(np.hypot(*(seg_hi[:2] - seg_lo[:2]))) <= 2 * radius + margin
    z_lo = model.defaults[2] + float(model.samples[:, 2].min())
    z_hi = model.defaults[2] + float(np.linalg.norm(model.samples, axis=1).max() if "joint" in model.free
                                     else model.samples[:, 2].max())
    if "z" in model.free:
        z_lo, z_hi = z_lo + model.z_range[0] - model.defaults[2], z_hi + model.z_range[1] - model.defaults[2]
    if seg_hi[2] > z_hi + margin or seg_lo[2] < z_lo - margin:
        return False
    return float(np.hypot(*(seg_hi[:2] - seg_lo[:2]))) <= 2 * radius + margin


def _outline(sub: np.ndarray, origin: tuple[int, int], scene: "_Scene", config: PerceptionConfig):
    """World rays of a mask's border pixels and of the background pixels just outside it (only where the
    background is farther away, so that an occluder's edge is not taken for the object's outline). ``sub``:
    the mask on its bounding box, whose corner is ``origin`` in the scene's crop."""
    hgt, wid = scene.keep.shape
    x, y = origin
    x0, y0 = max(x - 2, 0), max(y - 2, 0)
    x1, y1 = min(x + sub.shape[1] + 2, wid), min(y + sub.shape[0] + 2, hgt)
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    m[y - y0:y - y0 + sub.shape[0], x - x0:x - x0 + sub.shape[1]] = sub
    kernel = np.ones((3, 3), np.uint8)
    inner = m & (1 - cv2.erode(m, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0))
    outer = cv2.dilate(m, kernel) & (1 - m)
    d = scene.depth[y0:y1, x0:x1]
    seg_depth = d[m.astype(bool)]
    seg_depth = seg_depth[seg_depth > 0]
    if len(seg_depth) == 0:
        return None
    background = (d > 0) & (~scene.keep[y0:y1, x0:x1] | (d > np.percentile(seg_depth, 98) + 0.01))
    outer = outer.astype(bool) & background
    vi, ui = np.nonzero(inner)
    vo, uo = np.nonzero(outer)
    rng = np.random.default_rng(1)
    if len(vi) > config.max_outline:
        k = rng.choice(len(vi), config.max_outline, replace=False)
        vi, ui = vi[k], ui[k]
    if len(vo) > config.max_outline:
        k = rng.choice(len(vo), config.max_outline, replace=False)
        vo, uo = vo[k], uo[k]
    if len(vi) < 5 or len(vo) < 5:
        return None
    return (scene.rays[vi + y0, ui + x0].astype(np.float64), scene.rays[vo + y0, uo + x0].astype(np.float64))


def _one_per_label(found: list[tuple]) -> tuple[list[tuple], list[tuple]]:
    """Each known object is in the cell once, and one obstacle: keep the best-scoring mask per label (the
    biggest of the obstacles); the others are returned apart (something else that merely resembles the
    object, or a fragment of it)."""
    best: dict[str, tuple] = {}
    for f in found:
        if f[0] not in best or (f[2], f[3]) > (best[f[0]][2], best[f[0]][3]):
            best[f[0]] = f
    obstacles = [f for f in best.values() if MODELS[f[0]].kind == "obstacle"]
    if len(obstacles) > 1:  # one obstacle in the cell: the biggest mask is it
        biggest = max(obstacles, key=lambda f: (f[3], f[2]))
        best = {k: f for k, f in best.items() if MODELS[k].kind != "obstacle" or f is biggest}
    kept = {id(f) for f in best.values()}
    return [best[k] for k in sorted(best)], [f for f in found if id(f) not in kept]


def _mount_levers(found: list[tuple], views: Views) -> None:
    """The switch lever sits on its base: take the (far better determined) yaw of a detected base nearby
    and refit the lever's pivot and tilt with it."""
    labels = [f[0] for f in found]
    if "switch_lever" not in labels or "switch_base" not in labels:
        return
    i, j = labels.index("switch_lever"), labels.index("switch_base")
    lever, base = found[i][1], found[j][1]
    if np.linalg.norm(lever[:2] - base[:2]) > 0.03:
        return
    model = MODELS["switch_lever"]
    fixed = ObjectModel(model.label, model.parts, ("x", "y", "joint"), model.defaults, model.symmetry, model.kind,
                        model.report, model.knob_radius, model.joint_range, model.z_range, model.samples, model.normals,
                        model.sample_part)
    pts, tol = found[i][5]
    # (yaw + pi, -tilt) is the same lever: try both tilts at the base's yaw and keep the better fit.
    theta = np.repeat(lever[None], 2, axis=0)
    theta[:, 3] = base[3]
    theta[:, :2] = base[:2]  # the pivot stands over the base's centre
    theta[:, 4] = [abs(lever[4]), -abs(lever[4])]
    theta = refine(fixed, pts, theta, 3, delta=0.002, cutoff=0.01)
    theta = refine_projective(fixed, pts, views.eye, theta, 3)
    score, _, _ = view_scores(fixed, theta, pts[:300], tol[:300], views)
    refined = theta[int(np.argmax(score))]
    found[i] = (found[i][0], refined, *found[i][2:])
