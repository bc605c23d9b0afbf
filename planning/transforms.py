"""Small rigid-transform helpers shared by planning, the twin and learning code.

Everything is numpy float64 and batched over leading dimensions, so the same function serves one
pose in a control loop and a million poses in a data-set pass. Conventions, fixed once here:

* poses are 4x4 homogeneous matrices ``T = [[R, p], [0, 1]]`` mapping child to parent (world);
* rotation vectors (axis * angle, radians) are what the RL action and ``pose_to_vec6`` use;
* rpy follows URDF: fixed axes, ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``;
* quaternions are ``(w, x, y, z)`` with ``w >= 0`` on output.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "rotvec_to_matrix",
    "matrix_to_rotvec",
    "rpy_to_matrix",
    "matrix_to_rpy",
    "quat_to_matrix",
    "matrix_to_quat",
    "make_pose",
    "translation",
    "pose_inverse",
    "pose_to_vec6",
    "vec6_to_pose",
    "apply_delta",
    "rotation_angle",
    "down_pose",
    "with_proper_rotation",
]

# Below this angle the Rodrigues coefficients switch to their Taylor series, where the closed forms
# lose digits to cancellation (1 - cos t suffers below ~1e-4).
_SMALL_ANGLE = 1e-4


def _as_vec(x: np.ndarray | list | tuple, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape[-1:] != (n,):
        raise ValueError(f"{name} must have shape (..., {n}), got {a.shape}")
    return a


def _as_mat(x: np.ndarray | list | tuple, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape[-2:] != (n, n):
        raise ValueError(f"{name} must have shape (..., {n}, {n}), got {a.shape}")
    return a


def _axis_rot(theta: np.ndarray | float, i: int, j: int) -> np.ndarray:
    """Rotation by theta in the (i, j) coordinate plane: the shared body of rot_x/y/z."""
    t = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(t), np.sin(t)
    R = np.zeros(t.shape + (3, 3))
    k = 3 - i - j
    R[..., k, k] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rot_x(theta: np.ndarray | float) -> np.ndarray:
    """Rotation matrix about x, shape ``theta.shape + (3, 3)``."""
    return _axis_rot(theta, 1, 2)


def rot_y(theta: np.ndarray | float) -> np.ndarray:
    """Rotation matrix about y, shape ``theta.shape + (3, 3)``."""
    return _axis_rot(theta, 2, 0)


def rot_z(theta: np.ndarray | float) -> np.ndarray:
    """Rotation matrix about z, shape ``theta.shape + (3, 3)``."""
    return _axis_rot(theta, 0, 1)


def _skew(v: np.ndarray) -> np.ndarray:
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -v[..., 2], v[..., 1]
    K[..., 1, 0], K[..., 1, 2] = v[..., 2], -v[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -v[..., 1], v[..., 0]
    return K


def rotvec_to_matrix(rotvec: np.ndarray | list | tuple) -> np.ndarray:
    """Rodrigues' formula ``R = I + a K + b K^2`` (K = skew(rotvec)), stable at zero angle."""
    v = _as_vec(rotvec, 3, "rotvec")
    t2 = np.sum(v * v, axis=-1)
    t = np.sqrt(t2)
    small = t < _SMALL_ANGLE
    ts = np.where(small, 1.0, t)  # avoid 0/0 on the branch np.where discards
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / (ts * ts))
    K = _skew(v)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_quat(R: np.ndarray | list | tuple) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0.

    Uses Shepperd's method (pick the largest of w, x, y, z to divide by) so it stays accurate for
    every rotation, including 180 degrees where the trace formula alone breaks down.
    """
    R = _as_mat(R, 3, "R")
    if 0 < R.size <= 36:  # one to four matrices: plain floats beat numpy's per-call overhead
        flat = R.reshape(-1, 3, 3)
        return np.stack([_matrix_to_quat_one(m) for m in flat]).reshape(R.shape[:-2] + (4,))
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # 4*q_i^2 for i = w, x, y, z
    cand = np.stack([1.0 + tr, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s21, s02, s10 = R[..., 2, 1] + R[..., 1, 2], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 0] + R[..., 0, 1]
    q = np.stack(
        [
            np.choose(k, [s / 4, d21 / s, d02 / s, d10 / s]),
            np.choose(k, [d21 / s, s / 4, s10 / s, s02 / s]),
            np.choose(k, [d02 / s, s10 / s, s / 4, s21 / s]),
            np.choose(k, [d10 / s, s02 / s, s21 / s, s / 4]),
        ],
        axis=-1,
    )
    q = np.where(q[..., :1] < 0.0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _matrix_to_quat_one(R: np.ndarray) -> np.ndarray:
    """``matrix_to_quat`` of one matrix in plain floats, the same operations in the same order (so the
    same bits) at a thirtieth of the cost (3 µs): the control loop converts a few poses per step."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    tr = m00 + m11 + m22
    cand = (1.0 + tr, 1.0 + m00 - m11 - m22, 1.0 - m00 + m11 - m22, 1.0 - m00 - m11 + m22)
    k = max(range(4), key=cand.__getitem__)  # the first of equal maxima, as np.argmax
    s = 2.0 * math.sqrt(max(cand[k], 1e-300))
    d21, d02, d10 = m21 - m12, m02 - m20, m10 - m01
    s21, s02, s10 = m21 + m12, m02 + m20, m10 + m01
    q = ((s / 4, d21 / s, d02 / s, d10 / s), (d21 / s, s / 4, s10 / s, s02 / s),
         (d02 / s, s10 / s, s / 4, s21 / s), (d10 / s, s02 / s, s21 / s, s / 4))[k]
    if q[0] < 0.0:
        q = tuple(-v for v in q)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([v / n for v in q])


def quat_to_matrix(quat: np.ndarray | list | tuple) -> np.ndarray:
    """Quaternion (w, x, y, z) -> rotation matrix; the quaternion is normalised first."""
    q = _as_vec(quat, 4, "quat")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12) or not np.all(np.isfinite(n)):
        raise ValueError("quaternion must be finite and non-zero (w, x, y, z)")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_rotvec(R: np.ndarray | list | tuple) -> np.ndarray:
    """Rotation matrix -> rotation vector with angle in [0, pi].

    Goes through the quaternion so that angles near pi (where ``R - R^T`` vanishes) keep their axis.
    """
    q = matrix_to_quat(R)
    v = q[..., 1:]
    sn = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(sn, q[..., 0])
    small = sn < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, sn))  # angle/sin(angle/2) -> 2
    return v * scale[..., None]


def rotation_angle(R: np.ndarray | list | tuple) -> np.ndarray:
    """Angle (radians, [0, pi]) of a rotation; ``rotation_angle(Ra.swapaxes(-1,-2) @ Rb)`` is a distance."""
    return np.linalg.norm(matrix_to_rotvec(R), axis=-1)


def rpy_to_matrix(rpy: np.ndarray | list | tuple) -> np.ndarray:
    """URDF rpy (roll, pitch, yaw) -> ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    a = _as_vec(rpy, 3, "rpy")
    return rot_z(a[..., 2]) @ rot_y(a[..., 1]) @ rot_x(a[..., 0])


def matrix_to_rpy(R: np.ndarray | list | tuple) -> np.ndarray:
    """Rotation matrix -> URDF rpy with pitch in [-pi/2, pi/2].

    At gimbal lock (|pitch| = pi/2) only roll -/+ yaw is defined; yaw is then set to 0 so the
    result still reproduces R exactly.
    """
    R = _as_mat(R, 3, "R")
    cp = np.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = np.arctan2(-R[..., 2, 0], cp)
    lock = cp < 1e-9
    yaw = np.where(lock, 0.0, np.arctan2(R[..., 1, 0], R[..., 0, 0]))
    roll = np.where(lock, np.arctan2(-R[..., 1, 2], R[..., 1, 1]), np.arctan2(R[..., 2, 1], R[..., 2, 2]))
    return np.stack([roll, pitch, yaw], axis=-1)


def make_pose(R: np.ndarray | list | tuple, p: np.ndarray | list | tuple) -> np.ndarray:
    """Assemble 4x4 poses from rotations (..., 3, 3) and positions (..., 3), broadcasting."""
    R = _as_mat(R, 3, "R")
    p = _as_vec(p, 3, "p")
    lead = np.broadcast_shapes(R.shape[:-2], p.shape[:-1])
    T = np.zeros(lead + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def translation(p: np.ndarray | list | tuple) -> np.ndarray:
    """Pure translation pose(s)."""
    p = _as_vec(p, 3, "p")
    return make_pose(np.broadcast_to(np.eye(3), p.shape[:-1] + (3, 3)), p)


def pose_inverse(T: np.ndarray | list | tuple) -> np.ndarray:
    """Inverse of rigid poses using ``R^T`` (exact for rigid transforms, cheaper than a general inverse)."""
    T = _as_mat(T, 4, "T")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def pose_to_vec6(T: np.ndarray | list | tuple) -> np.ndarray:
    """Pose -> (x, y, z, rx, ry, rz) with the rotation as a rotation vector (the RL/logging format)."""
    T = _as_mat(T, 4, "T")
    return np.concatenate([T[..., :3, 3], matrix_to_rotvec(T[..., :3, :3])], axis=-1)


def vec6_to_pose(v: np.ndarray | list | tuple) -> np.ndarray:
    """Inverse of ``pose_to_vec6``."""
    v = _as_vec(v, 6, "vec6")
    return make_pose(rotvec_to_matrix(v[..., 3:]), v[..., :3])


def apply_delta(
    T: np.ndarray | list | tuple, dpos: np.ndarray | list | tuple, drot: np.ndarray | list | tuple
) -> np.ndarray:
    """Apply an RL action (dx, dy, dz, dRx, dRy, dRz) to a TCP pose.

    The translation is in the world frame and the rotation vector ``drot`` is a world-frame rotation
    about the TCP itself, so rotating never moves the TCP: ``p' = p + dpos``, ``R' = exp(drot) @ R``.
    This keeps the action meaning independent of the current tool orientation.
    """
    T = _as_mat(T, 4, "T")
    dpos = _as_vec(dpos, 3, "dpos")
    drot = _as_vec(drot, 3, "drot")
    return make_pose(rotvec_to_matrix(drot) @ T[..., :3, :3], T[..., :3, 3] + dpos)


def down_pose(position, yaw: float = 0.0) -> np.ndarray:
    """TCP pose with the gripper pointing down (tool z = -world z), fingers closing along world x rotated by yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
    m[:3, 3] = position
    return m


def with_proper_rotation(T: np.ndarray | list | tuple, tol: float = 1e-6) -> np.ndarray:
    """Pose(s) whose rotation block drifted from a rotation by more than ``tol`` (|R^T R - I|), projected
    onto the nearest rotation (SVD); poses within ``tol`` come back unchanged, bit for bit. A pose that
    went through a float32 quaternion (SAPIEN's) and a few products drifts by ~1e-6, which the IK's
    check (the same ``tol``) refuses; leaving the others alone keeps every re-run that passed it identical."""
    T = _as_mat(T, 4, "T")
    R = T[..., :3, :3]
    err = np.abs(np.einsum("...ki,...kj->...ij", R, R) - np.eye(3)).max(axis=(-1, -2), initial=0.0)
    if not np.any(err > tol):
        return T
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    out = T.copy()
    out[..., :3, :3] = np.where((err > tol)[..., None, None], U @ Vt, R)
    return out
