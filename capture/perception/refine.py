"""Local refinement of pose hypotheses from where they start: robust Gauss-Newton on the model's distance
field (``refine``) or along each point's camera ray (``refine_projective``), either with the mask
outline's ray residuals (``Silhouette``), and Open3D's point-to-plane ICP projected onto the model's
free parameters (``icp_refine``)."""

from __future__ import annotations

import math

import numpy as np

from capture.perception.clouds import model_cloud, open3d
from capture.perception.models import ObjectModel, rot_z
from capture.perception.sdf import _body_pose, _rigid, model_raycast, model_sdf, model_sdf_jac

__all__ = ["refine", "refine_projective", "Silhouette", "icp_refine"]


def icp_refine(model: ObjectModel, cloud, theta: np.ndarray, max_distance: float = 0.006,
               iterations: int = 10, kernel: float = 0.002) -> np.ndarray:
    """Refine parameters ``theta`` (5,) with Open3D's point-to-plane ICP of the scene ``cloud`` to the model's
    surface cloud (Tukey kernel of width ``kernel``), then project the rigid 6-DoF result onto the model's
    free parameters (x, y, z, yaw, lever tilt; the others keep their values). Returns ``theta`` unchanged
    when the model is not one rigid body or ICP finds too few correspondences."""
    if _rigid(model) is None or not len(cloud.points):
        return theta
    reg = open3d().pipelines.registration
    result = reg.registration_icp(
        cloud, model_cloud(model), max_distance, np.linalg.inv(_body_pose(model, theta)),
        reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel)),
        reg.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5, max_iteration=iterations))
    t = np.linalg.inv(result.transformation)
    if result.fitness < 0.3 or not np.all(np.isfinite(t)):
        return theta
    out = theta.copy()
    free = set(model.free)
    for i, name in enumerate(("x", "y", "z")):
        if name in free:
            out[i] = t[i, 3]
    r = t[:3, :3]
    if _rigid(model) == "tilted":  # R = Rz(yaw) Ry(joint): the y axis stays horizontal
        yaw = math.atan2(-r[0, 1], r[1, 1])
        m = rot_z(yaw).T @ r
        joint = math.atan2(m[0, 2], m[0, 0])
    else:
        yaw, joint = math.atan2(r[1, 0], r[0, 0]), theta[4]
    if "yaw" in free:
        out[3] = yaw
    if "joint" in free:
        out[4] = np.clip(joint, *model.joint_range)
    if "z" in free:
        out[2] = np.clip(out[2], *model.z_range)
    if np.linalg.norm(out[:3] - theta[:3]) > 0.02:  # ICP ran off: keep the global search's pose
        return theta
    return out


def refine_projective(model: ObjectModel, points: np.ndarray, eye: np.ndarray, theta: np.ndarray, iterations: int,
                      delta: float = 0.002, cutoff: float = 0.008, silhouette: Silhouette | None = None) -> np.ndarray:
    """Robust Gauss-Newton over projective residuals: each point against the model surface along its own
    camera ray (the depth noise's direction), projected on the surface normal, plus the outline's rays.
    Unlike the nearest-surface distance, a point that the depth noise pushed off an edge keeps its own
    surface: no bias toward the far side. Points whose ray misses the model do not count. The Jacobian is
    exact: moving the surface by v at the ray's hit point h changes the residual by n . v."""
    theta = theta.copy()
    free = model.free_index
    nf = len(free)
    offset = points - eye
    t_obs = np.linalg.norm(offset, axis=1)
    dirs = offset / t_obs[:, None]
    lo, hi = model.joint_range
    tilted = any(p.tilted for p in model.parts)
    for _ in range(iterations):
        t_model, cos, n = model_raycast(model, eye, dirs, theta, normals=True)
        ok = np.isfinite(t_model)
        r = np.where(ok, t_obs[None] - t_model, 0.0) * cos
        h = eye[None, None, :] + np.where(ok, t_model, 0.0)[..., None] * dirs[None]  # hit points (B,N,3)
        rel = h - theta[:, None, :3]
        c, s = np.cos(theta[:, 3:4]), np.sin(theta[:, 3:4])
        jac = np.stack([n[..., 0], n[..., 1], n[..., 2],
                        n[..., 1] * rel[..., 0] - n[..., 0] * rel[..., 1],  # about world z through the origin
                        # about the lever's y axis (R_z(yaw) e_y) through the pivot: n . (a x rel)
                        n[..., 0] * (c * rel[..., 2]) + n[..., 1] * (s * rel[..., 2])
                        - n[..., 2] * (c * rel[..., 0] + s * rel[..., 1])], axis=-1)
        if not tilted:  # the joint moves tilted parts only (a model is all tilted or all not: see sdf._rigid)
            jac[..., 4] = 0.0
        jac = jac[..., free]
        if silhouette is not None:
            rs, js = silhouette.residuals_jac(model, theta)
            r = np.concatenate([r, silhouette.weight * rs], axis=1)
            jac = np.concatenate([jac, silhouette.weight * js[..., free]], axis=1)
            ok = np.concatenate([ok, np.ones(rs.shape, bool)], axis=1)
        a = np.abs(r)
        w = np.where(a < delta, 1.0, delta / np.maximum(a, 1e-12)) * (a < cutoff) * ok
        jw = jac * w[..., None]
        lhs = np.matmul(jw.transpose(0, 2, 1), jac) + 1e-6 * np.eye(nf)
        rhs = -np.matmul(jw.transpose(0, 2, 1), r[..., None])[..., 0]
        step = np.linalg.solve(lhs, rhs[..., None])[..., 0]
        lin = [i for i, idx in enumerate(free) if idx < 3]
        ang = [i for i, idx in enumerate(free) if idx >= 3]
        if lin:
            norm = np.linalg.norm(step[:, lin], axis=1, keepdims=True)
            step[:, lin] *= np.minimum(1.0, 0.005 / np.maximum(norm, 1e-12))
        if ang:
            step[:, ang] = np.clip(step[:, ang], -0.1, 0.1)
        theta[:, free] += step
        if "joint" in model.free:
            theta[:, 4] = np.clip(theta[:, 4], lo, hi)
        if "z" in model.free:
            theta[:, 2] = np.clip(theta[:, 2], *model.z_range)
    return theta


class Silhouette:
    """Rays of a mask's outline: ``inside`` rays (the mask's border pixels) must hit the model, ``outside``
    rays (background just beyond it) must miss it. Each ray is sampled at ``depths`` (rays, S)."""

    def __init__(self, eye: np.ndarray, inside: np.ndarray, outside: np.ndarray, centre: np.ndarray,
                 radius: float, step: float = 0.002, weight: float = 1.0) -> None:
        self.n_in, self.weight = len(inside), weight
        rays = np.concatenate([inside, outside])
        t_c = (rays @ (centre - eye)) / np.einsum("ij,ij->i", rays, rays)
        offsets = np.arange(-radius, radius + step / 2, step)
        depths = t_c[:, None] + offsets[None, :]
        self.shape = depths.shape
        self.points = (eye[None, None, :] + depths[..., None] * rays[:, None, :]).reshape(-1, 3)

    def narrow(self, model: ObjectModel, theta: np.ndarray, keep: int = 9) -> "Silhouette":
        """The same rays with only the ``keep`` samples each around where the ray passes nearest to the
        model at ``theta`` (a refinement moves the model by millimetres: the nearest sample stays there)."""
        if keep >= self.shape[1]:
            return self
        # every third sample first (a distance field changes by at most the step between samples), then
        # the nearest of that sample and its two neighbours
        coarse = self.points.reshape(*self.shape, 3)[:, ::3]
        sd = model_sdf(model, coarse.reshape(-1, 3), theta[None])[0].reshape(coarse.shape[:2])
        first = np.clip(3 * np.argmin(sd, axis=1) - keep // 2, 0, self.shape[1] - keep)
        idx = first[:, None] + np.arange(keep)[None, :]
        out = object.__new__(Silhouette)
        out.n_in, out.weight, out.shape = self.n_in, self.weight, (self.shape[0], keep)
        out.points = np.take_along_axis(self.points.reshape(*self.shape, 3), idx[..., None], axis=1).reshape(-1, 3)
        return out

    def agreement(self, model: ObjectModel, theta: np.ndarray, tol: float = 0.0025) -> float:
        """Share of the outline's rays that agree with the model at ``theta`` (hit inside, miss outside)."""
        return float((self.residuals(model, theta[None])[0] < tol).mean())

    def residuals_jac(self, model: ObjectModel, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``residuals`` and their derivatives (B, rays, 5) (those of each ray's nearest sample)."""
        sd, jac = model_sdf_jac(model, self.points, theta)
        b = len(theta)
        sd = sd.reshape(b, *self.shape)
        nearest = np.argmin(sd, axis=2)
        m = np.take_along_axis(sd, nearest[..., None], axis=2)[..., 0]
        jac = np.take_along_axis(jac.reshape(b, *self.shape, 5), nearest[..., None, None], axis=2)[:, :, 0]
        hit, cut = m[:, :self.n_in] > 0, m[:, self.n_in:] < 0
        r = np.concatenate([np.where(hit, m[:, :self.n_in], 0.0), np.where(cut, -m[:, self.n_in:], 0.0)], axis=1)
        j = np.concatenate([jac[:, :self.n_in] * hit[..., None], -jac[:, self.n_in:] * cut[..., None]], axis=1)
        return r, j

    def residuals(self, model: ObjectModel, theta: np.ndarray) -> np.ndarray:
        """(B, rays): how far an inside ray misses the model, how deep an outside ray cuts into it."""
        m = model_sdf(model, self.points, theta).reshape(len(theta), *self.shape).min(axis=2)
        return np.concatenate([np.maximum(m[:, :self.n_in], 0.0), np.maximum(-m[:, self.n_in:], 0.0)], axis=1)


def refine(model: ObjectModel, points: np.ndarray, theta: np.ndarray, iterations: int,
           delta: float = 0.003, cutoff: float = 0.02, silhouette: Silhouette | None = None) -> np.ndarray:
    """Robust Gauss-Newton on the free parameters (Huber below ``delta``, points beyond ``cutoff`` ignored),
    over the points' distances to the model surface and, if given, the outline's ray residuals."""
    theta = theta.copy()
    free = model.free_index
    nf = len(free)
    lo, hi = model.joint_range
    for _ in range(iterations):
        r, jac = model_sdf_jac(model, points, theta)
        if silhouette is not None:
            rs, js = silhouette.residuals_jac(model, theta)
            r = np.concatenate([r, silhouette.weight * rs], axis=1)
            jac = np.concatenate([jac, silhouette.weight * js], axis=1)
        jac = jac[..., free]  # (B, N, nf)
        a = np.abs(r)
        w = np.where(a < delta, 1.0, delta / np.maximum(a, 1e-12)) * (a < cutoff)
        jw = jac * w[..., None]
        lhs = np.matmul(jw.transpose(0, 2, 1), jac) + 1e-6 * np.eye(nf)
        rhs = -np.matmul(jw.transpose(0, 2, 1), r[..., None])[..., 0]
        step = np.linalg.solve(lhs, rhs[..., None])[..., 0]
        # Trust region: at most 1 cm and 0.3 rad a step.
        lin = [i for i, idx in enumerate(free) if idx < 3]
        ang = [i for i, idx in enumerate(free) if idx >= 3]
        if lin:
            n = np.linalg.norm(step[:, lin], axis=1, keepdims=True)
            step[:, lin] *= np.minimum(1.0, 0.01 / np.maximum(n, 1e-12))
        if ang:
            step[:, ang] = np.clip(step[:, ang], -0.3, 0.3)
        theta[:, free] += step
        if "joint" in model.free:
            theta[:, 4] = np.clip(theta[:, 4], lo, hi)
        if "z" in model.free:
            theta[:, 2] = np.clip(theta[:, 2], *model.z_range)
    return theta
