"""FK against hand-computed geometry, closed-form IK round trips, limits, and the single/batched APIs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planning import kinematics as K
from planning import transforms as tf
from planning import zu3

N_ROUND_TRIP = 10_000
POS_TOL = 1e-9  # m
ROT_TOL = 1e-9  # rad


def random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(zu3.LOWER, zu3.UPPER, size=(n, 6))


def pose_errors(Ta: np.ndarray, Tb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position distance (m) and rotation angle (rad) between pose arrays."""
    dp = np.linalg.norm(Ta[..., :3, 3] - Tb[..., :3, 3], axis=-1)
    dr = tf.rotation_angle(np.swapaxes(Ta[..., :3, :3], -1, -2) @ Tb[..., :3, :3])
    return dp, dr


def wrap(a: np.ndarray) -> np.ndarray:
    return np.mod(a + math.pi, 2 * math.pi) - math.pi


# ---- forward kinematics -------------------------------------------------------------------------


def test_fk_zero_configuration_matches_hand_computation() -> None:
    F = K.fk_frames(np.zeros(6))
    origins = F[:, :3, 3]
    expected = [
        (0, 0, 0.15055),
        (0, 0, 0.15055),
        (0.248, 0, 0.15055),
        (0.476, 0.115, 0.15055),
        (0.476, 0.115, 0.03305),
        (0.476, 0.0085, 0.03305),
    ]
    np.testing.assert_allclose(origins, expected, atol=1e-15)
    # Flange: y6 = world z, z6 = world -y (joint-6 axis points back towards the base plane's -y).
    np.testing.assert_allclose(F[5, :3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(K.tcp_pose(np.zeros(6))[:3, 3], (0.476, 0.0085 - zu3.TCP_OFFSET, 0.03305), atol=1e-15)


def test_fk_matches_naive_urdf_chain() -> None:
    rng = np.random.default_rng(1)
    q = random_q(rng, 50)
    T = np.broadcast_to(np.eye(4), (50, 4, 4))
    for i, j in enumerate(zu3.JOINTS):
        origin = tf.make_pose(tf.rpy_to_matrix(j.rpy), j.xyz)
        T = T @ origin @ tf.make_pose(tf.rot_z(q[:, i]), np.zeros(3))
    np.testing.assert_allclose(K.fk(q), T, atol=1e-14)
    assert K.fk_frames(q.reshape(5, 10, 6)).shape == (5, 10, 6, 4, 4)


def test_jacobian_matches_finite_differences() -> None:
    q = np.array([0.3, 1.7, -1.2, 0.9, -1.1, 0.4])
    J = K.jacobian(q, tcp=True)
    eps = 1e-6
    num = np.zeros((6, 6))
    T0 = K.tcp_pose(q)
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = eps
        T1 = K.tcp_pose(q + dq)
        num[:3, i] = (T1[:3, 3] - T0[:3, 3]) / eps
        num[3:, i] = tf.matrix_to_rotvec(T1[:3, :3] @ T0[:3, :3].T) / eps
    np.testing.assert_allclose(J, num, atol=1e-5)


# ---- inverse kinematics: accuracy ----------------------------------------------------------------


def test_ik_round_trip_10000_random_configurations() -> None:
    """Every valid branch of every pose reproduces it to 1e-9 m / 1e-9 rad; no pose is excluded."""
    rng = np.random.default_rng(2024)
    q = random_q(rng, N_ROUND_TRIP)
    T = K.fk(q)
    qs, valid = K.ik_batch(T)
    assert qs.shape == (N_ROUND_TRIP, 8, 6) and valid.shape == (N_ROUND_TRIP, 8)
    assert np.all(np.isfinite(qs))
    # Each pose came from a valid configuration, so at least one branch must survive.
    assert valid.any(axis=1).all()
    dp, dr = pose_errors(K.fk(qs), T[:, None])
    assert dp[valid].max() < POS_TOL, dp[valid].max()
    assert dr[valid].max() < ROT_TOL, dr[valid].max()
    # Branches are distinct solutions, not copies of one: a generic pose has several.
    assert valid.sum(axis=1).mean() > 4
    # Every valid branch is inside the limits.
    assert np.all(qs[valid] >= zu3.LOWER) and np.all(qs[valid] <= zu3.UPPER)


def test_ik_nearest_batch_recovers_the_generating_configuration() -> None:
    rng = np.random.default_rng(7)
    q = random_q(rng, N_ROUND_TRIP)
    # Joint precision is only ~1e-16/|sin q5| (and ~sqrt(eps) at a straight elbow), so keep away
    # from the wrist and elbow singularities by 1e-6 for this joint-space comparison.
    q = q[(np.abs(np.sin(q[:, 4])) > 1e-6) & (np.abs(np.sin(q[:, 2])) > 1e-6)]
    qn, ok = K.ik_nearest_batch(K.fk(q), q)
    assert ok.all()
    assert np.abs(qn - q).max() < 1e-9


def test_ik_near_singularities_still_accurate() -> None:
    """Wrist (q5 ~ 0, pi) and elbow (q3 ~ 0) singular poses: pose accuracy holds right up to them."""
    rng = np.random.default_rng(3)
    q = random_q(rng, 3000)
    q[:1000, 4] = rng.choice([0.0, math.pi, -math.pi], 1000) + rng.choice([0, 1e-14, -1e-11, 1e-8], 1000)
    q[1000:2000, 2] = rng.choice([0.0, 1e-13, -1e-9, 1e-6], 1000)
    q[2000:, 4] = 0.0
    q[2000:, 2] = 0.0
    T = K.fk(q)
    qs, valid = K.ik_batch(T)
    dp, dr = pose_errors(K.fk(qs), T[:, None])
    assert dp[valid].max() < POS_TOL and dr[valid].max() < ROT_TOL
    qn, ok = K.ik_nearest_batch(T, q)
    assert ok.all()
    dp, dr = pose_errors(K.fk(qn), T)
    assert dp.max() < POS_TOL and dr.max() < ROT_TOL
    # At the exactly singular wrist q6 is taken from q_current, so the current configuration is kept.
    exact = slice(2000, 3000)
    assert np.abs(qn[exact] - q[exact]).max() < 1e-6


# ---- inverse kinematics: API behaviour -----------------------------------------------------------


def test_ik_all_contains_2pi_copies_all_within_limits_and_exact() -> None:
    rng = np.random.default_rng(11)
    for q in random_q(rng, 30):
        T = K.fk(q)
        sols = K.ik_all(T)
        assert sols.ndim == 2 and sols.shape[1] == 6 and len(sols) > 0
        assert np.all(sols >= zu3.LOWER) and np.all(sols <= zu3.UPPER)
        dp, dr = pose_errors(K.fk(sols), T)
        assert dp.max() < POS_TOL and dr.max() < ROT_TOL
        # The generating q itself is among them (exactly, not only modulo 2 pi).
        assert np.abs(sols - q).max(axis=1).min() < 1e-8
        # Every representative of each joint in range appears: count copies of the generating branch.
        expected = 1
        for j in (0, 4, 5):
            expected *= sum(zu3.LOWER[j] <= q[j] + k * 2 * math.pi <= zu3.UPPER[j] for k in (-1, 0, 1))
        near = np.abs(wrap(sols - q)).max(axis=1) < 1e-8
        assert near.sum() == expected
        # No duplicates.
        d = np.abs(sols[:, None] - sols[None]).max(axis=-1) + np.eye(len(sols))
        assert d.min() > 1e-9


def test_ik_all_agrees_with_ik_batch() -> None:
    rng = np.random.default_rng(12)
    q = random_q(rng, 40)
    T = K.fk(q)
    qb, vb = K.ik_batch(T)
    for i in range(len(q)):
        sols = K.ik_all(T[i])
        for s in qb[i][vb[i]]:
            assert np.abs(sols - s).max(axis=1).min() < 1e-12
        # ...and every ik_all solution is a 2 pi copy of a valid ik_batch branch.
        for s in sols:
            assert np.abs(wrap(qb[i][vb[i]] - s)).max(axis=1).min() < 1e-9


def test_ik_nearest_returns_current_q_and_matches_batch() -> None:
    rng = np.random.default_rng(5)
    q = random_q(rng, 200)
    T = K.fk(q)
    q_cur = np.clip(q + rng.normal(0, 0.3, q.shape), zu3.LOWER, zu3.UPPER)
    qb, okb = K.ik_nearest_batch(T, q_cur)
    for i in range(len(q)):
        res = K.ik_nearest(T[i], q[i])
        assert res.reachable and res.reason == K.REASON_OK
        np.testing.assert_allclose(res.q, q[i], atol=1e-9)
        single = K.ik_nearest(T[i], q_cur[i])
        assert single.reachable == okb[i]
        np.testing.assert_array_equal(single.q, qb[i])
        # It is the nearest of all solutions in max-abs joint distance.
        sols = K.ik_all(T[i])
        assert np.abs(single.q - q_cur[i]).max() <= np.abs(sols - q_cur[i]).max(axis=1).min() + 1e-12


def test_ik_tcp_nearest_round_trip() -> None:
    q = zu3.HOME_Q
    res = K.ik_tcp_nearest(K.tcp_pose(q), q)
    assert res.reachable
    np.testing.assert_allclose(res.q, q, atol=1e-9)
    # Home puts the TCP at zu3.HOME_TCP pointing straight down (HOME_Q is given to 1e-6 rad).
    T = K.tcp_pose(q)
    np.testing.assert_allclose(T[:3, 3], zu3.HOME_TCP, atol=1e-5)
    assert T[2, 2] < -1 + 1e-9


@pytest.mark.parametrize(
    ("position", "reason"),
    [
        ((2.0, 0.0, 0.5), K.REASON_BEYOND_REACH),
        ((0.0, 0.0, 1.5), K.REASON_BEYOND_REACH),  # above the base: far matters more than the cylinder
        ((0.3, -0.2, -0.45), K.REASON_BEYOND_REACH),
        ((0.01, 0.02, 0.4), K.REASON_BASE_CYLINDER),
        ((-0.05, 0.08, 0.1), K.REASON_BASE_CYLINDER),
    ],
)
def test_unreachable_pose_reports_reason_without_nan(position: tuple[float, float, float], reason: str) -> None:
    T = tf.make_pose(tf.rot_x(math.pi), position)
    # Put the wrist centre p5 (not the flange) at `position` so the cylinder case is unambiguous.
    T[:3, 3] += K.D6 * T[:3, 2]
    res = K.ik_nearest(T, zu3.HOME_Q)
    assert not res.reachable and res.q is None and res.reason == reason
    assert len(K.ik_all(T)) == 0
    q, valid = K.ik_batch(T[None])
    assert not valid.any() and np.all(np.isfinite(q))
    qn, ok = K.ik_nearest_batch(T[None], zu3.HOME_Q[None])
    assert not ok[0]
    np.testing.assert_array_equal(qn[0], zu3.HOME_Q)  # held, finite


def test_joint_limit_reason_for_reachable_pose_outside_limits() -> None:
    """Upper arm pointing below the -1.48 rad limit: geometrically solvable, but no legal branch."""
    q = np.array([1.4291232, -1.50330327, -0.04935144, 1.77595451, 1.24813062, 2.05819368])
    T = K.fk(q)
    res = K.ik_nearest(T, np.zeros(6))
    assert not res.reachable and res.q is None and res.reason == K.REASON_JOINT_LIMITS
    assert len(K.ik_all(T)) == 0
    # The same configuration with q2 nudged inside its limit is solvable again.
    q[1] = -1.47
    assert K.ik_nearest(K.fk(q), np.zeros(6)).reachable


def test_batched_shapes_and_input_validation() -> None:
    rng = np.random.default_rng(9)
    q = random_q(rng, 12).reshape(3, 4, 6)
    T = K.fk(q)
    qs, valid = K.ik_batch(T)
    assert qs.shape == (3, 4, 8, 6) and valid.shape == (3, 4, 8)
    qn, ok = K.ik_nearest_batch(T, q)
    assert qn.shape == (3, 4, 6) and ok.all()
    bad = T[0, 0].copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        K.ik_nearest(bad, q[0, 0])
    skew = T[0, 0].copy()
    skew[:3, :3] *= 1.1
    with pytest.raises(ValueError, match="proper rotation"):
        K.ik_batch(skew[None])
    with pytest.raises(ValueError, match="one pose"):
        K.ik_nearest(T[0], q[0, 0])
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        K.fk(np.zeros(5))


# ---- planning.transforms (kept here: the IK tests lean on them for their error measures) -------------


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return tf.quat_to_matrix(rng.normal(size=(n, 4)))


def test_rotvec_round_trip_including_zero_and_pi() -> None:
    rng = np.random.default_rng(21)
    axes = rng.normal(size=(2000, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, math.pi, 1500), [0.0, 1e-9, 1e-5, 1e-4, math.pi - 1e-9], np.full(495, math.pi)])
    rv = axes * angles[:, None]
    R = tf.rotvec_to_matrix(rv)
    np.testing.assert_allclose(np.swapaxes(R, 1, 2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    back = tf.matrix_to_rotvec(R)
    np.testing.assert_allclose(tf.rotvec_to_matrix(back), R, atol=1e-12)
    gen = angles < math.pi - 1e-6  # at pi, rv and -rv are the same rotation
    np.testing.assert_allclose(back[gen], rv[gen], atol=1e-12)
    # Rodrigues agrees with a plain axis rotation.
    np.testing.assert_allclose(tf.rotvec_to_matrix([0, 0, 0.7]), tf.rot_z(0.7), atol=1e-15)


def test_quaternions_of_a_few_matrices_have_the_bits_of_the_batched_path() -> None:
    # One to four matrices take a plain-float path; replay compares logged poses byte for byte.
    rng = np.random.default_rng(23)
    R = np.concatenate([random_rotations(rng, 300), tf.rotvec_to_matrix(np.array([[math.pi, 0, 0], [0, 0, 1e-9]])),
                        np.eye(3)[None], np.diag([-1.0, 1.0, -1.0])[None]])
    batched = tf.matrix_to_quat(R)  # more than four: the numpy path
    assert np.array_equal(batched, np.stack([tf.matrix_to_quat(m) for m in R]))
    assert np.array_equal(batched[:3], tf.matrix_to_quat(R[:3])) and tf.matrix_to_quat(R[:2][None]).shape == (1, 2, 4)
    assert tf.matrix_to_quat(np.zeros((0, 3, 3))).shape == (0, 4)


def test_quaternion_and_rpy_round_trips() -> None:
    rng = np.random.default_rng(22)
    R = random_rotations(rng, 2000)
    q = tf.matrix_to_quat(R)
    assert np.all(q[:, 0] >= 0)
    np.testing.assert_allclose(tf.quat_to_matrix(q), R, atol=1e-14)
    rpy = tf.matrix_to_rpy(R)
    np.testing.assert_allclose(tf.rpy_to_matrix(rpy), R, atol=1e-13)
    # URDF order: R = Rz(yaw) Ry(pitch) Rx(roll).
    np.testing.assert_allclose(
        tf.rpy_to_matrix([0.1, 0.2, 0.3]), tf.rot_z(0.3) @ tf.rot_y(0.2) @ tf.rot_x(0.1), atol=1e-15
    )
    # Gimbal lock still reproduces the matrix.
    Rl = tf.rpy_to_matrix([0.4, math.pi / 2, -0.2])
    np.testing.assert_allclose(tf.rpy_to_matrix(tf.matrix_to_rpy(Rl)), Rl, atol=1e-12)
    np.testing.assert_allclose(tf.quat_to_matrix([1, 0, 0, 0]), np.eye(3))
    with pytest.raises(ValueError, match="non-zero"):
        tf.quat_to_matrix([0, 0, 0, 0])


def test_pose_helpers() -> None:
    rng = np.random.default_rng(23)
    T = tf.make_pose(random_rotations(rng, 100), rng.normal(size=(100, 3)))
    np.testing.assert_allclose(tf.pose_inverse(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-14)
    np.testing.assert_allclose(tf.vec6_to_pose(tf.pose_to_vec6(T)), T, atol=1e-12)
    v = tf.pose_to_vec6(tf.make_pose(tf.rot_x(0.5), (1, 2, 3)))
    np.testing.assert_allclose(v, (1, 2, 3, 0.5, 0, 0), atol=1e-15)


def test_apply_delta_translates_in_world_and_rotates_about_tcp() -> None:
    T = tf.make_pose(tf.rot_x(math.pi), (0.3, 0.0, 0.3))  # pointing down
    T2 = tf.apply_delta(T, (0.01, 0.0, -0.02), (0.0, 0.0, 0.5))
    np.testing.assert_allclose(T2[:3, 3], (0.31, 0.0, 0.28), atol=1e-15)  # rotation does not move the TCP
    np.testing.assert_allclose(T2[:3, :3], tf.rot_z(0.5) @ T[:3, :3], atol=1e-15)  # world z, not tool z
    # Tool z points down, so a world-z rotation is a tool rotation by -0.5 about its own z.
    np.testing.assert_allclose(T2[:3, :3], T[:3, :3] @ tf.rot_z(-0.5), atol=1e-15)
    batch = tf.apply_delta(np.broadcast_to(T, (4, 4, 4)), np.zeros((4, 3)), np.zeros(3))
    np.testing.assert_allclose(batch, np.broadcast_to(T, (4, 4, 4)))


def test_a_float32_drifted_goal_is_re_orthonormalised_and_a_proper_one_kept_bit_for_bit() -> None:
    """A TCP goal that went through float32 poses drifts past the IK's 1e-6 check (a light_switch 2D
    episode re-run on its plant truth did: 1.03e-6); ``JointMotion`` projects only such goals."""
    from planning.control import JointMotion

    q = np.array([0.3, 1.2, -1.4, 1.6, -1.57, 0.2])
    T = K.tcp_pose(q)
    assert np.array_equal(tf.with_proper_rotation(T), T)
    drifted = T.copy()
    drifted[:3, :3] *= 1.0 + 2e-6  # |R^T R - I| = 4e-6
    with pytest.raises(ValueError, match="re-orthonormalise"):
        K.ik_tcp_nearest(drifted, q)
    fixed = tf.with_proper_rotation(drifted)
    R = fixed[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) > 0
    np.testing.assert_allclose(fixed, T, atol=1e-5)
    assert JointMotion().command(drifted, q) is not None
    batch = tf.with_proper_rotation(np.stack([T, drifted]))
    assert np.array_equal(batch[0], T)  # a proper pose in a batch is kept as it is
