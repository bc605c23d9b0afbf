"""Robot-obstacle distance: the paper's vertex-based D_ro and an exact box-box distance to compare with.

D_ro (paper §3.3.2) is the minimum distance between a few key vertices on the robot (the sixth joint and
end effector; the arm too where the obstacle's rail reaches it) and a grid of vertices on the obstacle's
upper surface, plus optional Gaussian noise D_n that stands for the error of such sparse vertices. The
exact distance is between the robot's collision boxes and the obstacle box (separating-axis overlap test,
then vertex-box and edge-edge distances).
"""

from __future__ import annotations

import math

import numpy as np

from twincell.errors import ConfigError, UnknownNameError

__all__ = [
    "ROBOT_KEY_POINTS",
    "ROBOT_VERTICES",
    "robot_key_points",
    "robot_vertices",
    "obstacle_key_vertices",
    "vertex_distance",
    "box_box_distance",
    "box_box_overlap",
]

# Candidate key vertices (link, point in link frame), most collision-prone first; n picks the first n.
ROBOT_KEY_POINTS: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("link_6", (0.0, 0.0, -0.02)),          # sixth joint
    ("gripper_base", (0.0, 0.0, 0.03)),     # gripper body centre
    ("gripper_base", (0.045, 0.0, 0.06)),   # gripper body, +x lower edge
    ("gripper_base", (-0.045, 0.0, 0.06)),  # gripper body, -x lower edge
    ("finger_left", (0.005, 0.0, 0.05)),    # fingertip
    ("finger_right", (-0.005, 0.0, 0.05)),  # fingertip
    ("gripper_base", (0.0, 0.025, 0.06)),
    ("gripper_base", (0.0, -0.025, 0.06)),
    ("link_5", (0.0, 0.0, 0.0)),
    ("gripper_base", (0.045, 0.0, 0.0)),
    ("gripper_base", (-0.045, 0.0, 0.0)),
    ("link_5", (0.0, 0.055, 0.0)),
    # the arm: wrist 1, the forearm (elbow to wrist), the upper arm
    ("link_4", (0.0, 0.0, 0.0)),
    ("link_4", (0.0, -0.06, 0.0)),
    ("link_3", (0.2, 0.0, -0.115)),
    ("link_3", (0.114, 0.0, -0.115)),
    ("link_3", (0.03, 0.0, -0.115)),
    ("link_3", (0.0, 0.0, -0.07)),
    ("link_2", (0.248, 0.0, 0.0)),
    ("link_2", (0.124, 0.0, 0.0)),
)

# The robot's key vertices by the obstacle's motion: on the parts its rail can reach (the paper's "prone to
# collision"). The 1D rail runs at 18 cm over x = 0.40 m, where only the sixth joint and the gripper meet it:
# the paper's six. The 2D rail also runs to x = 0.25 m, beside the upper arm, and the 3D one climbs to 38 cm,
# the forearm's height; there the paper's six are blind to most collisions (docs/learning.md, Table 3), so D_ro
# also watches the arm.
ROBOT_VERTICES = {"1d": 6, "2d": 20, "3d": 20}


def robot_key_points(n: int) -> tuple[tuple[str, tuple[float, float, float]], ...]:
    if not 1 <= n <= len(ROBOT_KEY_POINTS):
        raise ConfigError(f"robot key vertices must be between 1 and {len(ROBOT_KEY_POINTS)}, got {n}")
    return ROBOT_KEY_POINTS[:n]


def robot_vertices(motion: str, n: int | None = None) -> int:
    """``n``, or where it is None the number of key vertices for the obstacle's ``motion`` (``ROBOT_VERTICES``)."""
    if n is not None:
        return n
    if motion not in ROBOT_VERTICES:
        raise UnknownNameError("motion", motion, ROBOT_VERTICES)
    return ROBOT_VERTICES[motion]


def obstacle_key_vertices(pose: np.ndarray, half: np.ndarray, n: int) -> np.ndarray:
    """A k×k grid (n = k²) over the obstacle's upper face, corners included, in world coordinates."""
    k = math.isqrt(n)
    if k * k != n or k < 1:
        raise ConfigError(f"obstacle key vertices must be a square number (1, 4, 9, 16, ...), got {n}")
    s = np.linspace(-1.0, 1.0, k) if k > 1 else np.zeros(1)
    gx, gy = np.meshgrid(s * half[0], s * half[1], indexing="ij")
    local = np.stack([gx.ravel(), gy.ravel(), np.full(n, half[2]), np.ones(n)], axis=1)
    return (local @ pose.T)[:, :3]


def vertex_distance(robot_points: np.ndarray, obstacle_points: np.ndarray) -> float:
    """min over pairs of |p_r - p_o|: the paper's D_ro before noise."""
    diff = robot_points[:, None, :] - obstacle_points[None, :, :]
    return float(np.sqrt(np.min(np.einsum("ijk,ijk->ij", diff, diff))))


_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.count_nonzero(_CORNERS[a] != _CORNERS[b]) == 1])


def _corners(pose: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(k, 8, 3) world corners of k boxes."""
    local = _CORNERS[None] * half[:, None, :]
    return np.einsum("kij,knj->kni", pose[:, :3, :3], local) + pose[:, None, :3, 3]


def _point_box(points: np.ndarray, pose: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Distance of points (k, m, 3) to box k."""
    local = np.einsum("kji,kmj->kmi", pose[:, :3, :3], points - pose[:, None, :3, 3])
    excess = np.maximum(np.abs(local) - half[:, None, :], 0.0)
    return np.linalg.norm(excess, axis=-1)


def _segment_segment(p1, q1, p2, q2) -> np.ndarray:
    """Distance between segments [p1,q1] and [p2,q2], broadcast over leading dims (Ericson §5.1.9)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("...i,...i", d1, d1)
    e = np.einsum("...i,...i", d2, d2)
    f = np.einsum("...i,...i", d2, r)
    c = np.einsum("...i,...i", d1, r)
    b = np.einsum("...i,...i", d1, d2)
    denom = a * e - b * b
    s = np.where(denom > 1e-15, np.clip((b * f - c * e) / np.where(denom > 1e-15, denom, 1.0), 0, 1), 0.0)
    t = (b * s + f) / e
    s = np.where(t < 0, np.clip(-c / a, 0, 1), np.where(t > 1, np.clip((b - c) / a, 0, 1), s))
    t = np.clip(t, 0, 1)
    diff = (p1 + d1 * s[..., None]) - (p2 + d2 * t[..., None])
    return np.linalg.norm(diff, axis=-1)


def _overlap(pa, ha, pb, hb) -> np.ndarray:
    """Separating-axis test for k box pairs: True where they intersect."""
    ra, rb = pa[:, :3, :3], pb[:, :3, :3]
    axes = [ra[:, :, i] for i in range(3)] + [rb[:, :, i] for i in range(3)]
    axes += [np.cross(ra[:, :, i], rb[:, :, j]) for i in range(3) for j in range(3)]
    t = pb[:, :3, 3] - pa[:, :3, 3]
    separated = np.zeros(len(pa), dtype=bool)
    for ax in axes:
        norm = np.linalg.norm(ax, axis=1)
        ok = norm > 1e-9
        ax = ax / np.where(ok, norm, 1.0)[:, None]
        proj_a = np.sum(np.abs(np.einsum("kij,ki->kj", ra, ax)) * ha, axis=1)
        proj_b = np.sum(np.abs(np.einsum("kij,ki->kj", rb, ax)) * hb, axis=1)
        separated |= ok & (np.abs(np.einsum("ki,ki->k", t, ax)) > proj_a + proj_b)
    return ~separated


def box_box_overlap(pose_a: np.ndarray, half_a: np.ndarray, pose_b: np.ndarray, half_b: np.ndarray) -> np.ndarray:
    """True where k pairs of oriented boxes intersect. Pairs whose bounding spheres are apart are
    answered without the separating-axis test, which is what makes many-cell collision checks cheap."""
    gap = np.linalg.norm(pose_a[:, :3, 3] - pose_b[:, :3, 3], axis=1) - np.linalg.norm(half_a, axis=1) \
        - np.linalg.norm(half_b, axis=1)
    out = np.zeros(len(pose_a), dtype=bool)
    near = np.flatnonzero(gap <= 0.0)
    if len(near):
        out[near] = _overlap(pose_a[near], half_a[near], pose_b[near], half_b[near])
    return out


def box_box_distance(pose_a: np.ndarray, half_a: np.ndarray, pose_b: np.ndarray, half_b: np.ndarray) -> np.ndarray:
    """Exact distance between k pairs of oriented boxes (0 where they overlap). Poses (k,4,4), halves (k,3)."""
    ca, cb = _corners(pose_a, half_a), _corners(pose_b, half_b)
    vertex = np.minimum(_point_box(ca, pose_b, half_b).min(axis=1), _point_box(cb, pose_a, half_a).min(axis=1))
    ea0, ea1 = ca[:, _EDGES[:, 0]][:, :, None], ca[:, _EDGES[:, 1]][:, :, None]
    eb0, eb1 = cb[:, _EDGES[:, 0]][:, None], cb[:, _EDGES[:, 1]][:, None]
    edge = _segment_segment(ea0, ea1, eb0, eb1).reshape(len(pose_a), -1).min(axis=1)
    return np.where(_overlap(pose_a, half_a, pose_b, half_b), 0.0, np.minimum(vertex, edge))
