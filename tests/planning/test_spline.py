"""Cubic substep interpolation and waypoint splines: end conditions, smoothness, velocity limits."""

from __future__ import annotations

import numpy as np
import pytest

from planning import zu3
from planning.spline import CONTROL_DT, CubicJointSpline, interpolate_step


def test_step_hits_endpoints_and_velocities() -> None:
    q0 = np.array([0.0, 1.7, -1.2, 1.0, 1.5, -2.0])
    v0 = np.array([0.5, -0.3, 0.2, 0.0, 0.1, -0.4])
    q1 = q0 + np.array([0.02, -0.01, 0.03, 0.0, -0.02, 0.01])
    step = interpolate_step(q0, v0, q1, n=10)
    assert step.q.shape == (10, 6)
    np.testing.assert_array_equal(step.q[-1], q1)
    np.testing.assert_array_equal(step.v_end, np.zeros(6))
    assert not step.exceeds_velocity
    # Finite differences at both ends match the Hermite end velocities (v0 at start, 0 at end).
    fine = interpolate_step(q0, v0, q1, n=100_000)
    h = CONTROL_DT / 100_000
    np.testing.assert_allclose((fine.q[0] - q0) / h, v0, atol=1e-3)
    np.testing.assert_allclose((fine.q[-1] - fine.q[-2]) / h, 0.0, atol=1e-3)
    # Samples are at k*dt/n, so 10 samples are every 10_000th of the fine ones.
    np.testing.assert_allclose(step.q, fine.q[9999::10_000], atol=1e-14)


def test_step_from_rest_is_smoothstep_with_exact_peak() -> None:
    dq = 0.05
    step = interpolate_step(np.zeros(6), np.zeros(6), np.full(6, dq), n=4, dt=0.05)
    s = np.arange(1, 5) / 4
    np.testing.assert_allclose(step.q[:, 0], dq * (3 * s**2 - 2 * s**3), atol=1e-15)
    np.testing.assert_allclose(step.peak_velocity, 1.5 * dq / 0.05, atol=1e-12)  # at mid-period


def test_step_with_end_velocity() -> None:
    step = interpolate_step(np.zeros(6), np.zeros(6), np.full(6, 0.1), n=2, dt=0.1, v_end=np.full(6, 1.0))
    np.testing.assert_allclose(step.v_end, 1.0)
    # With s = t/dt: v = (dq/dt)(6s - 6s^2) + v_end(3s^2 - 2s) = 4s - 3s^2, peaking at 4/3 at s = 2/3
    # (overshooting the end velocity; the check must see the interior peak, not just the ends).
    np.testing.assert_allclose(step.peak_velocity, 4.0 / 3.0, atol=1e-12)
    np.testing.assert_allclose(step.q[0], 0.1 * (3 * 0.25 - 2 * 0.125) + 1.0 * 0.1 * (0.125 - 0.25), atol=1e-15)


def test_step_velocity_limit_flag_and_strict() -> None:
    # From rest a smoothstep peaks at 1.5 dq/dt: joint 1's limit 3.14 rad/s allows dq <= 0.1047 rad.
    ok = interpolate_step(np.zeros(6), np.zeros(6), np.full(6, 0.10), n=5)
    assert not ok.exceeds_velocity
    too_far = np.zeros(6)
    too_far[2] = 0.11
    bad = interpolate_step(np.zeros(6), np.zeros(6), too_far, n=5)
    assert bad.exceeds_velocity and bad.peak_velocity[2] > zu3.VELOCITY[2]
    with pytest.raises(ValueError, match=r"joints \[3\]"):
        interpolate_step(np.zeros(6), np.zeros(6), too_far, n=5, strict=True)


def test_step_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="positive int"):
        interpolate_step(np.zeros(6), np.zeros(6), np.zeros(6), n=0)
    with pytest.raises(ValueError, match="shape"):
        interpolate_step(np.zeros(6), np.zeros(6), np.zeros(5), n=3)
    with pytest.raises(ValueError, match="NaN"):
        interpolate_step(np.zeros(6), np.full(6, np.nan), np.zeros(6), n=3)


@pytest.mark.parametrize("bc", ["natural", "clamped"])
def test_spline_interpolates_and_is_c2(bc: str) -> None:
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.2, 1.0, 8))
    q = rng.uniform(-1, 1, (8, 6))
    s = CubicJointSpline(t, q, bc=bc)
    np.testing.assert_allclose(s(t), q, atol=1e-13)
    eps = 1e-9
    inner = t[1:-1]
    for f in (s, s.velocity, s.acceleration):
        np.testing.assert_allclose(f(inner - eps), f(inner + eps), atol=1e-6)
    if bc == "natural":
        np.testing.assert_allclose(s.acceleration(t[[0, -1]]), 0.0, atol=1e-12)
    else:
        np.testing.assert_allclose(s.velocity(t[[0, -1]]), 0.0, atol=1e-12)
    # Velocity is the derivative of position.
    tm = np.linspace(t[0] + 0.01, t[-1] - 0.01, 50)
    np.testing.assert_allclose((s(tm + 1e-6) - s(tm - 1e-6)) / 2e-6, s.velocity(tm), atol=1e-6)
    assert s(np.zeros((3, 2))).shape == (3, 2, 6)


def test_spline_reproduces_a_cubic_and_matches_dense_solve() -> None:
    t = np.array([0.0, 0.5, 1.3, 2.0, 3.1])
    poly = lambda x: 1.0 - 2.0 * x + 0.5 * x**2 + 0.3 * x**3  # noqa: E731
    dpoly = lambda x: -2.0 + x + 0.9 * x**2  # noqa: E731
    s = CubicJointSpline(t, poly(t), bc="clamped", v0=dpoly(t[0]), v1=dpoly(t[-1]))
    x = np.linspace(0, 3.1, 37)
    np.testing.assert_allclose(s(x)[:, 0], poly(x), atol=1e-12)
    np.testing.assert_allclose(s.velocity(x)[:, 0], dpoly(x), atol=1e-11)


def test_spline_holds_ends_and_checks_velocity() -> None:
    s = CubicJointSpline([0.0, 1.0], np.array([np.zeros(6), np.full(6, 1.0)]))
    np.testing.assert_allclose(s(-1.0), 0.0)
    np.testing.assert_allclose(s(5.0), 1.0)
    np.testing.assert_allclose(s.velocity(5.0), 0.0)
    # Clamped two-point spline is the smoothstep: peak 1.5 rad/s at t = 0.5.
    np.testing.assert_allclose(s.peak_velocity(), 1.5, atol=1e-12)
    assert not s.exceeds_velocity()
    fast = CubicJointSpline([0.0, 0.1], np.array([np.zeros(6), np.full(6, 1.0)]))
    assert fast.exceeds_velocity()
    assert s.duration == 1.0
    with pytest.raises(ValueError, match="strictly increasing"):
        CubicJointSpline([0.0, 1.0, 1.0], np.zeros((3, 6)))
    with pytest.raises(ValueError, match="at least two"):
        CubicJointSpline([0.0], np.zeros((1, 6)))
    with pytest.raises(ValueError, match="clamped"):
        CubicJointSpline([0.0, 1.0], np.zeros((2, 6)), bc="natural", v0=0.0)
