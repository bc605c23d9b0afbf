"""Model-based registration: signed distances to the primitives, a batched robust Gauss-Newton (point to
model-surface) over many pose hypotheses at once for the global search, Open3D's point-to-plane ICP
(scene cloud to the model's dense surface cloud, robust kernel) for the refinement, a view score
(data-to-model inliers times model-to-data confirmation in the depth image), and the thin-plate fit from
its top face."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from capture.perception.models import ObjectModel, rot_y, rot_z
from twincell.errors import DependencyNotInstalled

__all__ = ["model_sdf", "refine", "view_scores", "fit_model", "model_sdf_jac", "model_raycast", "refine_projective", "fit_plate", "plate_view", "PlateView", "Views", "Silhouette", "open3d",
           "point_cloud", "model_cloud", "icp_refine"]


@functools.cache
def open3d():
    """The open3d module (imported on first use: it takes a while to load), limited to one thread. Open3D
    0.20 sums ICP's normal equations with a TBB ``parallel_reduce`` whose split depends on the threads'
    timing, so two calls on one frame differed in the last bits (227 distinct results in 300 repeats of
    one registration); ``OMP_NUM_THREADS`` does not reach TBB. One thread keeps ``perceive`` a pure
    function and is faster on these small clouds. The limit is process-wide: it holds for every Open3D
    call in the process (set once: asking for it costs 0.06 ms, eight times a frame)."""
    from twincell.numerics import PERCEPTION_FLAGS, check_cpu

    check_cpu(need=PERCEPTION_FLAGS)  # a clear error rather than SIGILL on a CPU without AVX
    try:
        import open3d as o3d  # noqa: PLC0415
    except ImportError as exc:
        raise DependencyNotInstalled("perception needs open3d: pip install open3d==0.20.* (and the system library "
                                     "libusb-1.0-0: apt-get install libusb-1.0-0)") from exc
    o3d.utility.set_max_threads(1)
    return o3d


def point_cloud(points: np.ndarray):
    """An Open3D point cloud of (N,3) world points."""
    o3d = open3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


_MODEL_CLOUDS: dict[str, object] = {}


def model_cloud(model: ObjectModel, spacing: float = 0.0015, limit: int = 2500):
    """The model's surface as an Open3D cloud with its (exact) outward normals, in the object frame at
    joint 0 (a tilted part: in the lever's frame), ``spacing`` apart or coarser so that it holds at most
    about ``limit`` points (ICP searches it once per correspondence). Built once per model; ICP's target."""
    cloud = _MODEL_CLOUDS.get(model.label)
    if cloud is None:
        from capture.perception.models import _sample_part  # noqa: PLC0415

        area = 0.0
        for part in model.parts:
            a, b, c = part.size if part.shape == "box" else (part.size[0], part.size[0], part.size[1])
            area += 8 * (a * b + b * c + a * c) if part.shape == "box" else 2 * math.pi * a * (a + 2 * c)
        spacing = max(spacing, math.sqrt(area / limit))
        pts, nrm = (np.concatenate(a) for a in zip(*(_sample_part(part, spacing) for part in model.parts)))
        # Only the outer surface: where two parts overlap (the bicylinder's waist), their inner walls go.
        outer = model_sdf(model, pts, np.zeros((1, 5)))[0] > -1e-4
        cloud = point_cloud(pts[outer])
        cloud.normals = open3d().utility.Vector3dVector(nrm[outer])
        _MODEL_CLOUDS[model.label] = cloud
    return cloud


def _rigid(model: ObjectModel) -> str | None:
    """How the model's parts move with its parameters: "frame" (all with the object frame), "tilted" (all
    with the lever frame) or None (a mix: not one rigid body)."""
    tilted = {p.tilted for p in model.parts}
    return None if len(tilted) > 1 else ("tilted" if tilted.pop() else "frame")


def _body_pose(model: ObjectModel, theta: np.ndarray) -> np.ndarray:
    m = model.pose_matrix(theta)
    if _rigid(model) == "tilted":
        m[:3, :3] = m[:3, :3] @ rot_y(float(theta[4]))
    return m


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

SIDE_FACE = 1.0  # share of the visible side face that the outline of a thin plate carries
SILHOUETTE_WEIGHT = 1.0  # outline ray residuals against point-to-surface residuals, in the final refinement


def model_sdf(model: ObjectModel, points: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Signed distance (B, N) of world points (N,3) to the model at each of B parameter rows (B,5)."""
    c, s = np.cos(theta[:, 3:4]), np.sin(theta[:, 3:4])
    dx = points[None, :, 0] - theta[:, 0:1]
    dy = points[None, :, 1] - theta[:, 1:2]
    qx = c * dx + s * dy
    qy = c * dy - s * dx
    qz = points[None, :, 2] - theta[:, 2:3]
    best = None
    for part in model.parts:
        if part.tilted:  # q in the lever frame: R_y(joint)^T q
            cj, sj = np.cos(theta[:, 4:5]), np.sin(theta[:, 4:5])
            ax, ay, az = cj * qx - sj * qz, qy, sj * qx + cj * qz
        else:
            ax, ay, az = qx, qy, qz
        cx, cy, cz = part.center
        if part.shape == "box":
            hx, hy, hz = part.size
            ex, ey, ez = np.abs(ax - cx) - hx, np.abs(ay - cy) - hy, np.abs(az - cz) - hz
            ox, oy, oz = np.maximum(ex, 0.0), np.maximum(ey, 0.0), np.maximum(ez, 0.0)
            sd = np.sqrt(ox * ox + oy * oy + oz * oz) + np.minimum(np.maximum(np.maximum(ex, ey), ez), 0.0)
        else:
            dr = np.hypot(ax - cx, ay - cy) - part.size[0]
            dz = np.abs(az - cz) - part.size[1]
            sd = np.minimum(np.maximum(dr, dz), 0.0) + np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
        best = sd if best is None else np.minimum(best, sd)
    return best


def model_sdf_jac(model: ObjectModel, points: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (B, N) as ``model_sdf`` and its exact derivatives (B, N, 5) with respect to the five
    parameters (x, y, z, yaw, joint), from the gradient of the nearest part's distance field."""
    c, s = np.cos(theta[:, 3:4]), np.sin(theta[:, 3:4])
    dx = points[None, :, 0] - theta[:, 0:1]
    dy = points[None, :, 1] - theta[:, 1:2]
    qx = c * dx + s * dy
    qy = c * dy - s * dx
    qz = np.broadcast_to(points[None, :, 2] - theta[:, 2:3], qx.shape)
    best = grad = None
    joint_d = None
    for part in model.parts:
        if part.tilted:  # a = R_y(joint)^T q
            cj, sj = np.cos(theta[:, 4:5]), np.sin(theta[:, 4:5])
            ax, ay, az = cj * qx - sj * qz, qy, sj * qx + cj * qz
        else:
            ax, ay, az = qx, qy, qz
        cx, cy, cz = part.center
        if part.shape == "box":
            hx, hy, hz = part.size
            sx, sy, sz = np.sign(ax - cx), np.sign(ay - cy), np.sign(az - cz)
            ex, ey, ez = np.abs(ax - cx) - hx, np.abs(ay - cy) - hy, np.abs(az - cz) - hz
            ox, oy, oz = np.maximum(ex, 0.0), np.maximum(ey, 0.0), np.maximum(ez, 0.0)
            out_len = np.sqrt(ox * ox + oy * oy + oz * oz)
            inner = np.maximum(np.maximum(ex, ey), ez)
            sd = out_len + np.minimum(inner, 0.0)
            outside = out_len > 0
            inv = 1.0 / np.maximum(out_len, 1e-12)
            ix, iy = (ex >= ey) & (ex >= ez), (ey > ex) & (ey >= ez)
            gx = sx * np.where(outside, ox * inv, ix)
            gy = sy * np.where(outside, oy * inv, iy)
            gz = sz * np.where(outside, oz * inv, ~ix & ~iy)
        else:
            rx, ry = ax - cx, ay - cy
            rad = np.hypot(rx, ry)
            nx, ny = rx / np.maximum(rad, 1e-12), ry / np.maximum(rad, 1e-12)
            sz = np.sign(az - cz)
            dr, dz = rad - part.size[0], np.abs(az - cz) - part.size[1]
            pr, pz = np.maximum(dr, 0.0), np.maximum(dz, 0.0)
            out_len = np.hypot(pr, pz)
            sd = np.minimum(np.maximum(dr, dz), 0.0) + out_len
            outside = out_len > 0
            inv = 1.0 / np.maximum(out_len, 1e-12)
            radial = np.where(outside, pr * inv, dr >= dz)
            gx, gy = nx * radial, ny * radial
            gz = sz * np.where(outside, pz * inv, dr < dz)
        if part.tilted:  # back to the object frame (G = R_y g); d a / d joint = (-az, 0, ax)
            jd = -gx * az + gz * ax
            gx, gz = cj * gx + sj * gz, cj * gz - sj * gx
        else:
            jd = np.zeros_like(sd)
        if best is None:
            best, grad, joint_d = sd, [gx, gy, gz], jd
        else:
            nearer = sd < best
            best = np.where(nearer, sd, best)
            grad = [np.where(nearer, new, old) for new, old in zip((gx, gy, gz), grad)]
            joint_d = np.where(nearer, jd, joint_d)
    gx, gy, gz = grad
    # q = R_z(yaw)^T (p - t): dq/dt = -R_z^T, dq/dyaw = (qy, -qx, 0)
    jac = np.stack([-(c * gx - s * gy), -(s * gx + c * gy), -gz, gx * qy - gy * qx, joint_d], axis=-1)
    return best, jac


def model_raycast(model: ObjectModel, eye: np.ndarray, dirs: np.ndarray, theta: np.ndarray,
                  normals: bool = False):
    """Where the rays ``eye + t * dirs`` (dirs (N,3) unit) first enter the model at each of the B parameter
    rows: t (B, N), inf where a ray misses, and |cos| of the angle between the ray and the surface normal
    there; with ``normals``, also the outward unit normals (B, N, 3) in the world."""
    c, s = np.cos(theta[:, 3:4]), np.sin(theta[:, 3:4])
    ex, ey, ez = eye[0] - theta[:, 0:1], eye[1] - theta[:, 1:2], eye[2] - theta[:, 2:3]  # (B,1)
    dx, dy, dz = dirs[None, :, 0], dirs[None, :, 1], dirs[None, :, 2]
    ox, oy, oz = c * ex + s * ey, c * ey - s * ex, ez + 0 * c  # origin in the object frame (B,1)
    vx, vy, vz = c * dx + s * dy, c * dy - s * dx, dz + 0 * c  # directions in the object frame (B,N)
    best = np.full(np.broadcast_shapes(vx.shape, ox.shape), np.inf)
    cos = np.ones_like(best)
    nrm = [np.zeros_like(best), np.zeros_like(best), np.ones_like(best)] if normals else None
    for part in model.parts:
        if part.tilted:
            cj, sj = np.cos(theta[:, 4:5]), np.sin(theta[:, 4:5])
            ax, ay, az = cj * ox - sj * oz, oy, sj * ox + cj * oz
            wx, wy, wz = cj * vx - sj * vz, vy, sj * vx + cj * vz
        else:
            ax, ay, az, wx, wy, wz = ox, oy, oz, vx, vy, vz
        ax, ay, az = ax - part.center[0], ay - part.center[1], az - part.center[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            if part.shape == "box":
                lo = hi = cos_in = axis_in = None
                for k, (o, w, h) in enumerate(((ax, wx, part.size[0]), (ay, wy, part.size[1]), (az, wz, part.size[2]))):
                    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
                    t1, t2 = (-h - o) / w, (h - o) / w
                    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
                    if lo is None:
                        lo, hi, cos_in, axis_in = near, far, np.abs(w), np.zeros(near.shape, np.int8)
                    else:
                        later = near > lo
                        cos_in = np.where(later, np.abs(w), cos_in)
                        axis_in = np.where(later, k, axis_in)
                        lo, hi = np.maximum(lo, near), np.minimum(hi, far)
                if normals:  # the entry face faces the ray: -sign(w) along its axis
                    part_n = [np.where(axis_in == k, -np.sign(w), 0.0) for k, w in enumerate((wx, wy, wz))]
            else:
                r, h = part.size[0], part.size[1]
                qa = wx * wx + wy * wy
                qb = 2 * (ax * wx + ay * wy)
                qc = ax * ax + ay * ay - r * r
                disc = qb * qb - 4 * qa * qc
                root = np.sqrt(np.maximum(disc, 0.0))
                qa = np.maximum(qa, 1e-12)
                s1, s2 = (-qb - root) / (2 * qa), (-qb + root) / (2 * qa)
                s1, s2 = np.where(disc > 0, s1, np.inf), np.where(disc > 0, s2, -np.inf)
                wz_ = np.where(np.abs(wz) < 1e-12, 1e-12, wz)
                t1, t2 = (-h - az) / wz_, (h - az) / wz_
                near, far = np.minimum(t1, t2), np.maximum(t1, t2)
                side = s1 > near
                lo, hi = np.maximum(s1, near), np.minimum(s2, far)
                hx, hy = (ax + s1 * wx) / r, (ay + s1 * wy) / r
                cos_in = np.where(side, np.abs(hx * wx + hy * wy), np.abs(wz))
                if normals:
                    part_n = [np.where(side, hx, 0.0), np.where(side, hy, 0.0), np.where(side, 0.0, -np.sign(wz))]
        hit = (hi >= lo) & (lo > 0)
        t = np.where(hit, lo, np.inf)
        nearer = t < best
        best = np.where(nearer, t, best)
        cos = np.where(nearer, cos_in, cos)
        if normals:
            if part.tilted:  # part frame to object frame: R_y(joint)
                part_n = [cj * part_n[0] + sj * part_n[2], part_n[1], cj * part_n[2] - sj * part_n[0]]
            nrm = [np.where(nearer, new, old) for new, old in zip(part_n, nrm)]
    if not normals:
        return best, cos
    world = np.stack([c * nrm[0] - s * nrm[1], s * nrm[0] + c * nrm[1], nrm[2]], axis=-1)
    return best, cos, world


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
        if not tilted:  # the joint moves tilted parts only (a model is all tilted or all not: see _rigid)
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
