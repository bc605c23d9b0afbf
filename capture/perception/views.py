"""How well a pose explains the frame: ``Views`` (what the scorer reads of it: depth, colour classes,
camera, hidden pixels) and ``view_scores`` (data-to-model inliers times model-to-data confirmation
in the depth image): the similarity that the search and the labels rank by."""

from __future__ import annotations

import numpy as np

from capture.perception.models import ObjectModel
from capture.perception.sdf import model_sdf

__all__ = ["Views", "view_scores"]


class Views:
    """What the scorer needs of a frame: depth, colour classes, intrinsics, camera pose, hidden pixels."""

    def __init__(self, depth: np.ndarray, classes: np.ndarray, class_ids: dict[str, int], k: np.ndarray,
                 camera_pose: np.ndarray, sigma0: float, sigma2: float, hidden: np.ndarray | None = None) -> None:
        self.depth, self.classes, self.class_ids = depth, classes, class_ids
        self.hidden = hidden  # pixels where an excluded body (the robot) hides the scene, or None
        self.k, self.pose = k, camera_pose
        self.r_cw = camera_pose[:3, :3].T
        self.eye = camera_pose[:3, 3]
        self.sigma0, self.sigma2 = sigma0, sigma2

    def tol(self, z: np.ndarray) -> np.ndarray:
        """Agreement tolerance at depth z: twice the depth noise plus a millimetre."""
        return 0.001 + 2.0 * (self.sigma0 + self.sigma2 * z * z)


_SAMPLE_PARTS: dict[str, tuple] = {}


def _sample_parts(model: ObjectModel) -> tuple[np.ndarray, tuple[list[str], np.ndarray]]:
    """Per surface sample: whether its part is tilted, and its part's colour (names, index per sample)."""
    out = _SAMPLE_PARTS.get(model.label)
    if out is None:
        names = sorted({p.color for p in model.parts})
        out = (np.array([model.parts[i].tilted for i in model.sample_part], bool),
               (names, np.array([names.index(model.parts[i].color) for i in model.sample_part])))
        _SAMPLE_PARTS[model.label] = out
    return out


def view_scores(model: ObjectModel, theta: np.ndarray, points: np.ndarray, point_tol: np.ndarray,
                views: Views) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per hypothesis: (score, inlier fraction, confirmation). Inliers: segment points within tolerance of
    the model surface. Confirmation: of the model's camera-facing surface samples that project into the
    image with a depth return and are not hidden behind something nearer, the share where the camera sees
    that surface (depth within tolerance and the part's colour class)."""
    r = np.abs(model_sdf(model, points, theta))
    inlier = (r < point_tol).mean(axis=1)
    tilted, part_color = _sample_parts(model)
    s, n = model.samples, model.normals  # object frame (S,3)
    c, si = np.cos(theta[:, 3]), np.sin(theta[:, 3])
    rz = np.zeros((len(theta), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -si, si, c, 1.0
    eye_obj = np.einsum("bji,bj->bi", rz, views.eye[None] - theta[:, :3])  # the camera in each object frame
    if tilted.any():  # the lever's samples turn with the joint: (B,S,3)
        cj, sj = np.cos(theta[:, 4:5]), np.sin(theta[:, 4:5])
        s = np.repeat(s[None], len(theta), axis=0)
        n = np.repeat(n[None], len(theta), axis=0)
        for arr in (s, n):
            x, z = arr[..., 0].copy(), arr[..., 2].copy()
            arr[..., 0] = np.where(tilted, cj * x + sj * z, x)
            arr[..., 2] = np.where(tilted, cj * z - sj * x, z)
        facing_dot = np.einsum("bsi,bsi->bs", n, eye_obj[:, None, :] - s)
    else:
        facing_dot = eye_obj @ n.T - np.einsum("si,si->s", n, s)[None]
    # camera frame: pc = R_cw (R_z s + t - eye) = (R_cw R_z) s - R_cw R_z eye_obj
    m = np.matmul(views.r_cw[None], rz)  # (B,3,3)
    pc = np.matmul(s, m.transpose(0, 2, 1)) if s.ndim == 3 else np.matmul(s[None], m.transpose(0, 2, 1))
    pc = pc - np.einsum("bij,bj->bi", m, eye_obj)[:, None, :]
    x, y, z = pc[..., 0], pc[..., 1], pc[..., 2]
    # a surface seen at less than about 14 degrees is too oblique to confirm, but a thin obstacle high in
    # the cell shows its top face at less than that: 6 degrees for it
    facing = facing_dot > (0.1 if model.kind == "obstacle" else 0.25) * np.sqrt(x * x + y * y + z * z)
    zs = np.where(z > 1e-3, z, 1.0)
    h, w = views.depth.shape
    u = np.rint(views.k[0, 0] * x / zs + views.k[0, 2])
    v = np.rint(views.k[1, 1] * y / zs + views.k[1, 2])
    inside = facing & (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    flat = (np.clip(v, 0, h - 1).astype(np.int64) * w + np.clip(u, 0, w - 1).astype(np.int64))
    d_obs = np.take(views.depth.reshape(-1), flat)
    cls = np.take(views.classes.reshape(-1), flat)
    part_cls = np.array([views.class_ids[c] for c in part_color[0]], np.uint8)[part_color[1]]
    tol = views.tol(z)
    counted = inside & (d_obs > 0) & (d_obs > z - tol)
    confirmed = counted & (np.abs(d_obs - z) < tol) & (cls == part_cls[None])
    n_count = counted.sum(axis=1)
    conf = np.where(n_count >= 8, confirmed.sum(axis=1) / np.maximum(n_count, 1), 0.0)
    return inlier * conf, inlier, conf
