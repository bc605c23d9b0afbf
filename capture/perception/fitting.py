"""Stages 2-4 of ``perceive`` over one frame's masks (``_Fitting``, a colour class at a time): each
connected colour region's cloud, every model that could be it fitted and scored, the label that wins;
then one detection per label, the switch lever set on its base, and the unknown objects."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from capture.perception.clouds import point_cloud
from capture.perception.config import PerceptionConfig
from capture.perception.hypotheses import fit_model, label_score
from capture.perception.masks import CLASS_ID, _Scene
from capture.perception.models import MODELS, ObjectModel
from capture.perception.opencv import cv2
from capture.perception.plate import fit_plate, plate_view
from capture.perception.refine import refine, refine_projective
from capture.perception.results import Detection, PerceptionResult, UnknownObject
from capture.perception.sdf import model_sdf
from capture.perception.views import Views, view_scores


_KERNEL3 = np.ones((3, 3), np.uint8)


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
    """One model's fit to one mask (``hypotheses.fit_model``) and its label score
    (``hypotheses.label_score`` times the outline's agreement; without a fit, the search's own scores say
    how far off it is)."""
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
