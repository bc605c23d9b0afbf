"""Forward and closed-form inverse kinematics of the JAKA Zu3, vectorised with numpy.

The arm is UR-like: joints 2, 3 and 4 are parallel, joint 1 is vertical, and the wrist has lateral
offsets instead of a spherical centre, so the classic UR decoupling applies (wrist centre p5 first,
then q1, q5, q6, then a planar two-link problem for q2, q3 and the sum q2+q3+q4). All robot numbers
come from ``planning.zu3`` so this module and the simulator's URDF share one source of truth.

URDF convention (parent -> child):  ``T_child = T_parent @ Trans(xyz) @ Rot_rpy(rpy) @ Rz(q)``.

Solution indexing in the batched API: slot ``k = 4*i1 + 2*i5 + i3`` where ``i1`` picks the
shoulder (q1) branch, ``i5`` the wrist flip (sign of sin q5) and ``i3`` the elbow (sign of sin q3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planning import zu3
from planning.transforms import make_pose, rpy_to_matrix

__all__ = [
    "IKResult",
    "REASON_OK",
    "REASON_BEYOND_REACH",
    "REASON_BASE_CYLINDER",
    "REASON_JOINT_LIMITS",
    "fk_frames",
    "fk",
    "tcp_pose",
    "flange_to_tcp",
    "tcp_to_flange",
    "jacobian",
    "ik_all",
    "ik_batch",
    "ik_nearest",
    "ik_nearest_batch",
    "ik_tcp_nearest",
]

# ---- geometry, read off the URDF origins so a change in zu3.py flows through -------------------
_J = zu3.JOINTS
D1 = _J[0].xyz[2]  # base -> shoulder height (0.15055)
A2 = _J[2].xyz[0]  # upper arm (0.248)
A3 = _J[3].xyz[0]  # forearm (0.228)
D4 = -_J[3].xyz[2]  # lateral offset along the parallel axes (0.115)
D5 = -_J[4].xyz[1]  # wrist 1 -> wrist 2 (0.1175)
D6 = _J[5].xyz[1]  # wrist 2 -> flange (0.1065)

_TWO_PI = 2.0 * math.pi
_LOWER = zu3.LOWER.astype(np.float64)
_UPPER = zu3.UPPER.astype(np.float64)
# A solution this far past a limit (rad) is rounding, not a real violation; it is clipped back in.
_LIMIT_TOL = 1e-10
# |cos q3| up to 1 + this is treated as the straight/folded elbow (it moves the wrist < 1e-11 m).
_REACH_TOL = 1e-10
# Below this |sin q5| the wrist is treated as singular and q6 is set to the reference (the caller's
# current q6). Nearer the singularity q6 is only known to ~1e-16/|sin q5| rad anyway; substituting
# the reference costs at most |sin q5| * pi = 3e-10 rad of orientation (and ~3e-11 m).
_WRIST_SINGULAR = 1e-10

REASON_OK = "ok"
REASON_BEYOND_REACH = "target beyond reach"
REASON_BASE_CYLINDER = "target inside the base cylinder"
REASON_JOINT_LIMITS = "no solution within joint limits"


def _check_origins() -> None:
    """Fail loudly if zu3.py changes in a way the closed-form IK does not model."""
    expected_rpy = [(0, 0, 0), (math.pi / 2, 0, 0), (0, 0, 0), (0, 0, 0), (math.pi / 2, 0, 0), (-math.pi / 2, 0, 0)]
    zero_xyz = [(0, 1), (0, 1, 2), (1, 2), (1,), (0, 2), (0, 2)]
    for j, rpy, zeros in zip(_J, expected_rpy, zero_xyz, strict=True):
        if not np.allclose(j.rpy, rpy, atol=1e-12) or any(abs(j.xyz[i]) > 1e-12 for i in zeros):
            raise RuntimeError(
                f"planning.zu3 joint {j.name} (xyz={j.xyz}, rpy={j.rpy}) no longer matches the UR-like "
                "layout planning.kinematics' closed-form IK assumes; re-derive the IK before using it"
            )


_check_origins()

# Constant parent->child origin transforms Trans(xyz) @ Rot_rpy(rpy), stacked (6, 4, 4).
_ORIGINS = np.stack([make_pose(rpy_to_matrix(j.rpy), j.xyz) for j in _J])


@dataclass(frozen=True)
class IKResult:
    """Outcome of a single IK query: ``q`` is None exactly when ``reachable`` is False."""

    q: np.ndarray | None
    reachable: bool
    reason: str


# ---- forward kinematics ------------------------------------------------------------------------


def _as_q(q: np.ndarray | list | tuple, name: str = "q") -> np.ndarray:
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (6,):
        raise ValueError(f"{name} must have shape (..., 6) (six joint angles in rad), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf; joint angles must be finite")
    return a


def fk_frames(q: np.ndarray | list | tuple) -> np.ndarray:
    """World poses of the six child links (joint frames) for ``q`` (..., 6) -> (..., 6, 4, 4)."""
    q = _as_q(q)
    c, s = np.cos(q), np.sin(q)
    # ORIGIN_i @ Rz(q_i): the first two columns of the origin rotate, the rest is unchanged.
    L = np.broadcast_to(_ORIGINS, q.shape + (4, 4)).copy()
    col0 = _ORIGINS[:, :, 0] * c[..., None] + _ORIGINS[:, :, 1] * s[..., None]
    col1 = _ORIGINS[:, :, 1] * c[..., None] - _ORIGINS[:, :, 0] * s[..., None]
    L[..., 0] = col0
    L[..., 1] = col1
    out = np.empty_like(L)
    out[..., 0, :, :] = L[..., 0, :, :]
    for i in range(1, 6):
        out[..., i, :, :] = out[..., i - 1, :, :] @ L[..., i, :, :]
    return out


def fk(q: np.ndarray | list | tuple) -> np.ndarray:
    """Flange pose (frame of link 6) in the world/base frame, (..., 6) -> (..., 4, 4)."""
    return fk_frames(q)[..., 5, :, :]


def flange_to_tcp(T_flange: np.ndarray) -> np.ndarray:
    """Move flange pose(s) out along their own z by TCP_OFFSET (the gripper's tool centre point)."""
    T = np.array(T_flange, dtype=np.float64, copy=True)
    T[..., :3, 3] += zu3.TCP_OFFSET * T[..., :3, 2]
    return T


def tcp_to_flange(T_tcp: np.ndarray) -> np.ndarray:
    """Inverse of ``flange_to_tcp``: where the flange must be for the TCP to be at ``T_tcp``."""
    T = np.array(T_tcp, dtype=np.float64, copy=True)
    T[..., :3, 3] -= zu3.TCP_OFFSET * T[..., :3, 2]
    return T


def tcp_pose(q: np.ndarray | list | tuple) -> np.ndarray:
    """TCP pose = flange @ Trans(0, 0, TCP_OFFSET), (..., 6) -> (..., 4, 4)."""
    return flange_to_tcp(fk(q))


def jacobian(q: np.ndarray | list | tuple, tcp: bool = False) -> np.ndarray:
    """Geometric Jacobian (..., 6, 6): rows (v, w) in the world frame at the flange (or TCP) origin."""
    F = fk_frames(q)
    z = F[..., :, :3, 2]
    o = F[..., :, :3, 3]
    pe = F[..., 5, :3, 3]
    if tcp:
        pe = pe + zu3.TCP_OFFSET * F[..., 5, :3, 2]
    Jv = np.cross(z, pe[..., None, :] - o)
    return np.concatenate([np.swapaxes(Jv, -1, -2), np.swapaxes(z, -1, -2)], axis=-2)


# ---- inverse kinematics ------------------------------------------------------------------------


def _as_poses(T: np.ndarray | list | tuple, name: str = "T") -> np.ndarray:
    """Validate rigid poses (..., 4, 4): a bad pose would otherwise give silent garbage angles."""
    a = np.asarray(T, dtype=np.float64)
    if a.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4) (homogeneous poses), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    R = a[..., :3, :3]
    err = np.abs(np.einsum("...ki,...kj->...ij", R, R) - np.eye(3)).max(axis=(-1, -2), initial=0.0)
    bad = (err > 1e-6) | (np.linalg.det(R) < 0.0) if R.size else np.zeros(a.shape[:-2], bool)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}{list(idx) if idx else ''} has a rotation block that is not a proper rotation "
            f"(|R^T R - I| = {err[idx] if idx else float(err):.2e}); re-orthonormalise it"
        )
    return a


def _ik_core(T: np.ndarray, q6_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form IK for flange poses T (N, 4, 4).

    Returns raw solutions q (N, 8, 6) (angles not yet wrapped), ``reach`` (N, 8) (geometrically
    solvable), ``base_ok`` (N,) (wrist centre outside the d4 cylinder) and the elbow cosine (N, 8),
    the last two for explaining failures. ``q6_ref`` (N,) is used for q6 at a wrist singularity.
    """
    n = T.shape[0]
    x6, y6, z6 = T[:, :3, 0], T[:, :3, 1], T[:, :3, 2]
    p5 = T[:, :3, 3] - D6 * z6  # z6 == y5 for every q, so the wrist-2 origin is fixed by the pose

    # q1: the wrist centre's lateral coordinate along the joint-2 axis z2 = (s1, -c1, 0) is -d4.
    r = np.hypot(p5[:, 0], p5[:, 1])
    base_ok = r >= D4 * (1.0 - 1e-12)
    phi = np.arctan2(p5[:, 1], p5[:, 0])
    alpha = np.arcsin(np.clip(-D4 / np.maximum(r, 1e-300), -1.0, 1.0))
    q1 = np.stack([phi + alpha, phi + math.pi - alpha], axis=1)  # (N, 2)
    s1, c1 = np.sin(q1), np.cos(q1)

    def dot_z2(v: np.ndarray) -> np.ndarray:
        return s1 * v[:, None, 0] - c1 * v[:, None, 1]

    def dot_x1(v: np.ndarray) -> np.ndarray:
        return c1 * v[:, None, 0] + s1 * v[:, None, 1]

    # q5, q6 from z2 expressed in the flange frame: (s5 c6, -s5 s6, c5). Using atan2 of the full
    # triple (not acos / division by s5) keeps full precision near the wrist singularity.
    a, b, c = dot_z2(x6), dot_z2(y6), dot_z2(z6)  # (N, 2)
    h = np.hypot(a, b)
    sg = np.array([1.0, -1.0])  # i5 = 0: sin q5 >= 0, i5 = 1: sin q5 <= 0
    q5 = np.arctan2(sg * h[..., None], c[..., None])  # (N, 2, 2)
    q6 = np.arctan2(-sg * b[..., None], sg * a[..., None])
    q6 = np.where((h < _WRIST_SINGULAR)[..., None], q6_ref[:, None, None], q6)
    s6, c6 = np.sin(q6), np.cos(q6)

    # y4 = s6 x6 + c6 y6 = -sin(q234) x1 + cos(q234) z  ->  q234 and the wrist-1 origin p4.
    y4_x1 = s6 * dot_x1(x6)[..., None] + c6 * dot_x1(y6)[..., None]
    y4_z = s6 * x6[:, None, None, 2] + c6 * y6[:, None, None, 2]
    q234 = np.arctan2(-y4_x1, y4_z)

    # Planar two-link (a2, a3) in the (x1, z) plane from the shoulder p2 = (0, 0, d1) to p4.
    X = dot_x1(p5)[..., None] + D5 * y4_x1
    Y = (p5[:, 2] - D1)[:, None, None] + D5 * y4_z
    c3 = (X * X + Y * Y - A2 * A2 - A3 * A3) / (2.0 * A2 * A3)  # (N, 2, 2)
    reach = (np.abs(c3) <= 1.0 + _REACH_TOL) & base_ok[:, None, None]
    c3c = np.clip(c3, -1.0, 1.0)
    s3 = np.sqrt(1.0 - c3c * c3c)[..., None] * sg  # (N, 2, 2, 2): i3 = 0 elbow s3 >= 0
    q3 = np.arctan2(s3, c3c[..., None])
    q2 = np.arctan2(Y, X)[..., None] - np.arctan2(A3 * s3, A2 + A3 * c3c[..., None])
    q4 = q234[..., None] - q2 - q3

    shape = (n, 2, 2, 2)
    q = np.stack(
        [
            np.broadcast_to(q1[:, :, None, None], shape),
            q2,
            q3,
            q4,
            np.broadcast_to(q5[..., None], shape),
            np.broadcast_to(q6[..., None], shape),
        ],
        axis=-1,
    ).reshape(n, 8, 6)
    reach8 = np.broadcast_to(reach[..., None], shape).reshape(n, 8)
    c3_8 = np.broadcast_to(c3[..., None], shape).reshape(n, 8)
    return q, reach8, base_ok, c3_8


def _wrap_into_limits(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wrap angles to [-pi, pi), then shift by 2 pi where that brings them inside the limits."""
    w = np.mod(q + math.pi, _TWO_PI) - math.pi
    w = np.where(w < _LOWER - _LIMIT_TOL, w + _TWO_PI, w)
    w = np.where(w > _UPPER + _LIMIT_TOL, w - _TWO_PI, w)
    inside = (w >= _LOWER - _LIMIT_TOL) & (w <= _UPPER + _LIMIT_TOL)
    return np.clip(w, _LOWER, _UPPER), inside.all(axis=-1)


def _flatten_poses(T: np.ndarray | list | tuple, name: str) -> tuple[np.ndarray, tuple[int, ...]]:
    a = _as_poses(T, name)
    return a.reshape(-1, 4, 4), a.shape[:-2]


def ik_batch(T_flange: np.ndarray | list | tuple) -> tuple[np.ndarray, np.ndarray]:
    """All eight closed-form branches for flange poses (N, 4, 4) -> (q (N, 8, 6), valid (N, 8)).

    Each branch is wrapped into the joint limits (principal value in [-pi, pi) when it fits, else
    shifted by 2 pi). ``valid`` is False where the branch is unreachable or outside the limits; those
    rows hold finite but meaningless angles. Branch slot k = 4*i1 + 2*i5 + i3 (module docstring).
    At a wrist singularity (|sin q5| < 1e-10) the solutions form a continuum; the member with
    q6 = 0 is returned, and it can violate a limit where other members would not (use
    ``ik_nearest_batch``, which keeps the current q6). Leading dimensions beyond N are accepted.
    """
    T, lead = _flatten_poses(T_flange, "T_flange")
    q, reach, _, _ = _ik_core(T, np.zeros(T.shape[0]))
    q, inside = _wrap_into_limits(q)
    return q.reshape(lead + (8, 6)), (reach & inside).reshape(lead + (8,))


def _nearest_copies(q: np.ndarray, q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, the 2 pi copy of q (..., 6) inside the limits nearest q_ref; and whether one exists.

    Joint ranges are < 4 pi wide, so the copies k = -1, 0, 1 of the [-pi, pi) value cover them all.
    """
    w = np.mod(q + math.pi, _TWO_PI) - math.pi
    cand = w[..., None] + _TWO_PI * np.array([-1.0, 0.0, 1.0])
    lo, hi = (_LOWER - _LIMIT_TOL)[:, None], (_UPPER + _LIMIT_TOL)[:, None]
    ok = (cand >= lo) & (cand <= hi)
    dist = np.where(ok, np.abs(cand - q_ref[..., None]), np.inf)
    k = np.argmin(dist, axis=-1)
    best = np.take_along_axis(cand, k[..., None], -1)[..., 0]
    return np.clip(best, _LOWER, _UPPER), ok.any(axis=-1).all(axis=-1)


def _pick_nearest(q: np.ndarray, valid: np.ndarray, q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Among q (N, 8, 6) pick the valid one nearest q_ref (N, 6): max-abs difference, L2 tie-break."""
    d = np.abs(q - q_ref[:, None, :])
    cost = np.where(valid, d.max(axis=-1), np.inf)
    best = cost.min(axis=-1, keepdims=True)
    tie = np.where(cost <= best + 1e-12, (d * d).sum(axis=-1), np.inf)
    k = np.argmin(tie, axis=-1)
    return q[np.arange(q.shape[0]), k], np.isfinite(best[:, 0])


def ik_nearest_batch(
    T_flange: np.ndarray | list | tuple, q_current: np.ndarray | list | tuple
) -> tuple[np.ndarray, np.ndarray]:
    """Per pose, the solution (including 2 pi copies) nearest ``q_current``: (q (N, 6), ok (N,)).

    "Nearest" is the smallest max-abs joint difference (the joint that must travel furthest, which
    bounds the move time under equal joint speeds), ties broken by L2. Rows with ``ok`` False hold
    ``q_current`` unchanged, so the result is always finite and safe to command.
    """
    T, lead = _flatten_poses(T_flange, "T_flange")
    qc = _as_q(q_current, "q_current")
    qc = np.broadcast_to(qc, lead + (6,)).reshape(-1, 6)
    q, reach, _, _ = _ik_core(T, qc[:, 5])
    q, inside = _nearest_copies(q, qc[:, None, :])
    best, ok = _pick_nearest(q, reach & inside, qc)
    best = np.where(ok[:, None], best, qc)
    return best.reshape(lead + (6,)), ok.reshape(lead)


# Farthest the wrist-2 origin p5 can be from the shoulder point (0, 0, d1): arm stretched, d5 in line.
_MAX_P5_REACH = math.hypot(A2 + A3 + D5, D4)


def _explain(T: np.ndarray, reach: np.ndarray, base_ok: bool) -> str:
    """Why a single pose has no usable solution, most fundamental cause first.

    A pose can fail per branch by being too far or (within a2 - a3 = 2 cm of the shoulder) too close,
    but the two wrist-flip branches put p4 2*d5 apart, so "all too close" cannot happen: any
    geometric failure is reported as beyond reach.
    """
    p5 = T[:3, 3] - D6 * T[:3, 2]
    if np.linalg.norm(p5 - (0.0, 0.0, D1)) > _MAX_P5_REACH:
        return REASON_BEYOND_REACH
    if not base_ok:
        return REASON_BASE_CYLINDER
    if not reach.any():
        return REASON_BEYOND_REACH
    return REASON_JOINT_LIMITS


def _single_pose(T: np.ndarray | list | tuple, name: str) -> np.ndarray:
    a = _as_poses(T, name)
    if a.shape != (4, 4):
        raise ValueError(f"{name} must be one pose of shape (4, 4), got {a.shape}; use the *_batch functions")
    return a[None]


def ik_all(T_flange: np.ndarray | list | tuple) -> np.ndarray:
    """Every joint solution (k, 6) within the limits for one flange pose, 2 pi copies included.

    Joints 1, 5 and 6 span almost 4 pi, so one branch usually appears in up to 8 copies; duplicates
    (coinciding branches at singularities) are removed. Empty (0, 6) if unreachable. At a wrist
    singularity only the q6 = 0 member of the solution continuum is listed (see ``ik_batch``).
    """
    T = _single_pose(T_flange, "T_flange")
    q, reach, _, _ = _ik_core(T, np.zeros(1))
    out: list[np.ndarray] = []
    for sol in q[0][reach[0]]:
        w = np.mod(sol + math.pi, _TWO_PI) - math.pi
        copies = [
            [v for v in (w[j] - _TWO_PI, w[j], w[j] + _TWO_PI) if _LOWER[j] - _LIMIT_TOL <= v <= _UPPER[j] + _LIMIT_TOL]
            for j in range(6)
        ]
        if not all(copies):
            continue
        grids = np.meshgrid(*copies, indexing="ij")
        out.append(np.clip(np.stack([g.ravel() for g in grids], axis=-1), _LOWER, _UPPER))
    if not out:
        return np.zeros((0, 6))
    allq = np.concatenate(out)
    keep: list[int] = []
    for i in range(len(allq)):
        if not any(np.abs(allq[i] - allq[j]).max() < 1e-9 for j in keep):
            keep.append(i)
    return allq[keep]


def ik_nearest(T_flange: np.ndarray | list | tuple, q_current: np.ndarray | list | tuple) -> IKResult:
    """The solution nearest ``q_current`` (see ``ik_nearest_batch`` for the metric), never NaN.

    Unreachable poses give ``reachable=False``, ``q=None`` and one of the REASON_* strings.
    """
    T = _single_pose(T_flange, "T_flange")
    qc = _as_q(q_current, "q_current")
    if qc.shape != (6,):
        raise ValueError(f"q_current must have shape (6,), got {qc.shape}")
    q, reach, base_ok, _ = _ik_core(T, qc[None, 5])
    q, inside = _nearest_copies(q, qc[None, None, :])
    best, ok = _pick_nearest(q, reach & inside, qc[None])
    if ok[0]:
        return IKResult(q=best[0], reachable=True, reason=REASON_OK)
    return IKResult(q=None, reachable=False, reason=_explain(T[0], reach[0], bool(base_ok[0])))


def ik_tcp_nearest(T_tcp: np.ndarray | list | tuple, q_current: np.ndarray | list | tuple) -> IKResult:
    """``ik_nearest`` for a TCP pose (flange + TCP_OFFSET along the flange z)."""
    return ik_nearest(tcp_to_flange(_single_pose(T_tcp, "T_tcp")[0]), q_current)
