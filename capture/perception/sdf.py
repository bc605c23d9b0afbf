"""The models' geometry as functions of their parameters (x, y, z, yaw, lever tilt): the signed distance
of points to the primitives, its exact Jacobian, where camera rays first enter the model, and whether
(and how) the model moves as one rigid body. Every fit and score reads a model through these."""

from __future__ import annotations

import numpy as np

from capture.perception.models import ObjectModel, rot_y

__all__ = ["model_sdf", "model_sdf_jac", "model_raycast"]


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
