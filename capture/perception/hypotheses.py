"""One model on one mask: the global search (a yaw grid of hypotheses, or a few next to a tracked prior,
refined and scored as a batch), the refinement from the best of them (``fit_model``), and the label
score over the search's hypotheses and the codebook views around the fit (``label_score``)."""

from __future__ import annotations

import math

import numpy as np

from capture.perception.clouds import point_cloud
from capture.perception.models import ObjectModel
from capture.perception.refine import Silhouette, icp_refine, refine, refine_projective
from capture.perception.sdf import _rigid
from capture.perception.views import Views, view_scores

__all__ = ["fit_model", "label_score", "initial_hypotheses", "tracked_hypotheses", "codebook_views"]


SILHOUETTE_WEIGHT = 1.0  # outline ray residuals against point-to-surface residuals, in the final refinement


def initial_hypotheses(model: ObjectModel, points: np.ndarray, eye: np.ndarray, n_yaw: int) -> np.ndarray:
    """The global step: a yaw grid over the model's symmetry period (and two lever tilts), placed at the
    segment's centroid pushed away from the camera by a third of the model's size."""
    period = 2 * math.pi / max(model.symmetry, 1) if model.symmetry else 2 * math.pi
    centroid = np.median(points, axis=0)
    away = centroid[:2] - eye[:2]
    away /= max(np.linalg.norm(away), 1e-9)
    reach = np.abs(model.samples[:, :2]).max() / 3
    base = np.array(model.defaults, dtype=float)
    base[:2] = centroid[:2] + away * reach
    if "z" in model.free:
        base[2] = np.clip(np.percentile(points[:, 2], 90) if model.kind == "target" else centroid[2], *model.z_range)
    if model.symmetry == 0:  # no yaw to search: start from a ring of positions instead
        ring = np.arange(n_yaw) / n_yaw * 2 * math.pi
        theta = np.repeat(base[None], n_yaw, axis=0)
        theta[:, 0] += 0.004 * np.cos(ring)
        theta[:, 1] += 0.004 * np.sin(ring)
        return theta
    else:
        yaws = (np.arange(n_yaw) + 0.5) / n_yaw * period - period / 2
    joints = np.array([-0.4, 0.4]) if "joint" in model.free else np.array([base[4]])
    grid = np.array([[y, j] for y in yaws for j in joints])
    theta = np.repeat(base[None], len(grid), axis=0)
    theta[:, 3], theta[:, 4] = grid[:, 0], grid[:, 1]
    return theta


def tracked_hypotheses(model: ObjectModel, start: np.ndarray, turn: float = 0.15) -> np.ndarray:
    """The search of a tracked object: its previous parameters, turned by +-``turn`` rad of yaw (a part
    turned in the gripper or pushed), and a lever with its tilt the other way (flipped since)."""
    theta = np.repeat(np.asarray(start, float)[None], 3 if model.symmetry else 1, axis=0)
    if model.symmetry:
        theta[1, 3] -= turn
        theta[2, 3] += turn
    if "joint" in model.free:
        flipped = theta[:1].copy()
        flipped[0, 4] = -flipped[0, 4]
        theta = np.concatenate([theta, flipped])
    return theta


def fit_model(model: ObjectModel, points: np.ndarray, point_tol: np.ndarray, views: Views,
              n_yaw: int = 12, top: int = 10, outline=None, cloud=None,
              give_up: float = 0.0, method: str = "icp",
              start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float | None]:
    """Global yaw search (batched Gauss-Newton from a grid of hypotheses, scored against the view), then
    Open3D ICP of ``cloud`` (the mask's cloud; the points', if None) to the model from the best one, and for
    targets a last refinement along the points' own rays and on the outline's rays. Returns (parameters, scores of the search's refined
    hypotheses, outline agreement in [0, 1]: 1 without an outline). When no refined hypothesis scores
    ``give_up`` (this is not the object: the refinement cannot make it one), the search's best is returned
    with agreement None. ``method``: "icp" (Open3D) or "gauss-newton" (the constrained fit to the model's
    distance field, which fixtures and round caps always use) for the refinement after the search.
    ``start``: the parameters the object had in the previous frame (a tracking prior): the search is
    then only a few hypotheses next to them, and when none of those scores ``give_up`` the result says so
    (agreement None) for the caller to run the global search."""
    if model.kind == "fixture":  # context objects: a coarser fit is enough
        points, point_tol = points[:300], point_tol[:300]
    # The points come shuffled: coarse subsets for the search, all of them for the final refinement.
    some, some_tol = points[:300], point_tol[:300]
    if start is not None:
        theta = refine(model, points[:200], tracked_hypotheses(model, start), 3, cutoff=0.01)
        score, _, _ = view_scores(model, theta, some, some_tol, views)
    else:
        theta = initial_hypotheses(model, points, views.eye, n_yaw)
        few, few_tol = points[:100], point_tol[:100]
        theta = refine(model, few, theta, 4, cutoff=0.03)
        score, _, _ = view_scores(model, theta, few, few_tol, views)
        order = np.argsort(-score)[:max(top, 1)]
        theta = refine(model, points[:200], theta[order], 3, cutoff=0.01)
        score, _, _ = view_scores(model, theta, some, some_tol, views)
    best = int(np.argmax(score))
    if score[best] < give_up:
        return theta[best], score, None
    if model.symmetry == 0 or _rigid(model) is None or model.kind == "fixture" or method != "icp":
        # a round cap (ICP's free spin), no rigid body, or a fixture: a large part of a fixture's mask can
        # be what the model lacks (the drawer pulled out of its base), and there the constrained fit to
        # the model's own distance field scores the view better than ICP's (measured: docs/perception.md)
        final = refine(model, points, theta[best:best + 1], 4, delta=0.002, cutoff=0.008)
    else:
        final = icp_refine(model, point_cloud(points[:300]) if cloud is None else cloud, theta[best])[None]
    agreement = 1.0
    if outline is not None and model.kind == "target":
        radius = float(np.linalg.norm(model.samples, axis=1).max()) + 0.004
        centre = model.pose_matrix(final[0])[:3, 3]
        sil = Silhouette(views.eye, outline[0], outline[1], centre, radius, weight=SILHOUETTE_WEIGHT).narrow(model, final[0])
        final = refine_projective(model, points, views.eye, final, 3, silhouette=sil)
        agreement = sil.agreement(model, final[0])  # the outline must fit too: shape, not just surface
    return final[0], score, agreement


def codebook_views(model: ObjectModel, theta: np.ndarray) -> np.ndarray:
    """Views of the model next to a pose, one codebook step apart (1 degree of yaw, 1 mm): the neighbours
    a dense codebook of rendered views would hold around the best match."""
    steps = []
    if "yaw" in model.free:
        steps += [(3, math.radians(d)) for d in (-3, -2, -1, 1, 2, 3)]
    for idx in (0, 1):
        steps += [(idx, -0.001), (idx, 0.001)]
    if "z" in model.free:
        steps += [(2, -0.001), (2, 0.001)]
    if "yaw" not in model.free:
        steps += [(i, 2 * d) for i, d in steps if i < 2]
    out = np.repeat(theta[None], len(steps) + 1, axis=0)
    for row, (idx, d) in enumerate(steps, start=1):
        out[row, idx] += d
    return out


def label_score(model: ObjectModel, theta: np.ndarray, hypothesis_scores: np.ndarray, points: np.ndarray,
                point_tol: np.ndarray, views: Views, top: int = 10) -> float:
    """The paper's label attribution: the mean of the ``top`` best similarity scores of the mask against the
    model's views (the refined hypotheses of the global search and the codebook views around the fit)."""
    near, _, _ = view_scores(model, codebook_views(model, theta), points, point_tol, views)
    scores = np.sort(np.concatenate([near, np.asarray(hypothesis_scores, float)]))[::-1][:top]
    return float(scores.mean())
