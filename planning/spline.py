"""Cubic joint-space interpolation: smooth simulator substeps between policy steps, and waypoints.

The policy runs at 20 Hz but the simulator (and the real controller) want denser, smooth targets;
stepping the target straight to the new value would ask for an infinite jerk and excite the PD
drives. ``interpolate_step`` fills one control period with a cubic Hermite segment, and
``CubicJointSpline`` passes a C2 cubic through a whole list of waypoints. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planning import zu3

__all__ = ["CONTROL_DT", "StepInterpolation", "interpolate_step", "CubicJointSpline"]

CONTROL_DT = zu3.CONTROL_PERIOD  # policy / control period (s)
_VEL_TOL = 1e-9  # rad/s of slack so a move planned exactly at the limit is not flagged


def _vec(x: np.ndarray | list | tuple | float, d: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(d, float(a))
    if a.shape != (d,):
        raise ValueError(f"{name} must have shape ({d},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _peak_abs_velocity(b: np.ndarray, c: np.ndarray, d: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Exact max |v| of v(u) = b + 2c u + 3d u^2 over u in [0, h], elementwise (broadcasting).

    v is a parabola, so the max is at an end or at its vertex u* = -c / (3d) when that lies inside.
    """
    v0 = np.abs(b)
    v1 = np.abs(b + 2 * c * h + 3 * d * h * h)
    safe_d = np.where(d == 0.0, 1.0, d)
    us = np.where(d == 0.0, -1.0, -c / (3.0 * safe_d))
    inside = (us > 0.0) & (us < h)
    vs = np.where(inside, np.abs(b + 2 * c * us + 3 * d * us * us), 0.0)
    return np.maximum(np.maximum(v0, v1), vs)


@dataclass(frozen=True)
class StepInterpolation:
    """Result of ``interpolate_step``.

    ``q`` (n, 6): targets at t = dt*k/n for k = 1..n (the last row is the new target);
    ``v_end`` (6,): velocity at the end of the period (feed it back as the next ``v_prev``);
    ``peak_velocity`` (6,): exact max |dq/dt| of the segment per joint;
    ``exceeds_velocity``: True when any joint's peak is above its limit.
    """

    q: np.ndarray
    v_end: np.ndarray
    peak_velocity: np.ndarray
    exceeds_velocity: bool


def interpolate_step(
    q_prev: np.ndarray | list | tuple,
    v_prev: np.ndarray | list | tuple | float,
    q_target: np.ndarray | list | tuple,
    n: int,
    dt: float = CONTROL_DT,
    v_end: np.ndarray | list | tuple | float | None = None,
    velocity_limit: np.ndarray | None = None,
    strict: bool = False,
) -> StepInterpolation:
    """Cubic Hermite from (q_prev, v_prev) to (q_target, v_end) over one control period, sampled n times.

    ``v_end`` defaults to zero (clamped), so the arm is at rest on each new target: the safe choice
    when the next target is unknown. Velocity limits (default ``zu3.VELOCITY``) are checked on the
    exact segment peak; a violation is reported in ``exceeds_velocity`` (the substeps are still
    returned, so the caller decides whether to clip the action), or raised as ValueError if ``strict``.
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n (substeps per control period) must be a positive int, got {n!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive period in seconds, got {dt!r}")
    d = np.asarray(q_prev).shape[-1] if np.ndim(q_prev) else 6
    p0 = _vec(q_prev, d, "q_prev")
    p1 = _vec(q_target, d, "q_target")
    m0 = _vec(v_prev, d, "v_prev")
    m1 = np.zeros(d) if v_end is None else _vec(v_end, d, "v_end")
    limit = zu3.VELOCITY if velocity_limit is None else _vec(velocity_limit, d, "velocity_limit")

    # Power basis in u = t in [0, dt]: q = p0 + m0 u + c u^2 + e u^3.
    dp = p1 - p0
    c = (3.0 * dp - (2.0 * m0 + m1) * dt) / dt**2
    e = (-2.0 * dp + (m0 + m1) * dt) / dt**3
    u = (np.arange(1, n + 1) * (dt / n))[:, None]
    q = p0 + u * (m0 + u * (c + u * e))
    q[-1] = p1  # exact, not p1 + rounding
    peak = _peak_abs_velocity(m0, c, e, np.float64(dt))
    over = peak > limit + _VEL_TOL
    if strict and over.any():
        j = np.flatnonzero(over)
        raise ValueError(
            f"joint step over one {dt:.3g} s period needs {peak[j].round(3).tolist()} rad/s on joints "
            f"{(j + 1).tolist()}, above the limits {limit[j].tolist()}; shrink the action or raise n/dt"
        )
    return StepInterpolation(q=q, v_end=m1.copy(), peak_velocity=peak, exceeds_velocity=bool(over.any()))


class CubicJointSpline:
    """C2 cubic spline through joint waypoints ``q`` (m, d) at strictly increasing ``times`` (m,).

    ``bc="natural"``: zero acceleration at both ends. ``bc="clamped"``: end velocities ``v0``/``v1``
    (default zero, i.e. start and stop at rest, what a robot trajectory normally wants). Evaluating
    outside [times[0], times[-1]] holds the end waypoint rather than extrapolating a cubic.
    """

    def __init__(
        self,
        times: np.ndarray | list | tuple,
        q: np.ndarray | list | tuple,
        bc: str = "clamped",
        v0: np.ndarray | list | tuple | float | None = None,
        v1: np.ndarray | list | tuple | float | None = None,
    ) -> None:
        t = np.asarray(times, dtype=np.float64)
        y = np.asarray(q, dtype=np.float64)
        if y.ndim == 1:
            y = y[:, None]
        if t.ndim != 1 or y.ndim != 2 or len(t) != len(y):
            raise ValueError(f"times (m,) and q (m, d) must agree, got {t.shape} and {np.shape(q)}")
        if len(t) < 2:
            raise ValueError("a spline needs at least two waypoints")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
            raise ValueError("times and q must be finite")
        h = np.diff(t)
        if np.any(h <= 0):
            i = int(np.argmax(h <= 0))
            raise ValueError(f"times must be strictly increasing; times[{i + 1}]={t[i + 1]} <= times[{i}]={t[i]}")
        if bc not in ("natural", "clamped"):
            raise ValueError(f"bc must be 'natural' or 'clamped', got {bc!r}")
        if bc == "natural" and (v0 is not None or v1 is not None):
            raise ValueError("v0/v1 only apply to bc='clamped'")
        m, d = y.shape
        self.times, self.q, self.bc = t, y, bc

        # Tridiagonal system for the second derivatives M (moments), solved by the Thomas algorithm
        # (O(m), vectorised over the d joints) so long trajectories stay cheap.
        sub = np.zeros(m)
        diag = np.ones(m)
        sup = np.zeros(m)
        rhs = np.zeros((m, d))
        slope = np.diff(y, axis=0) / h[:, None]
        sub[1:-1], diag[1:-1], sup[1:-1] = h[:-1], 2.0 * (h[:-1] + h[1:]), h[1:]
        rhs[1:-1] = 6.0 * (slope[1:] - slope[:-1])
        if bc == "clamped":
            a0 = np.zeros(d) if v0 is None else _vec(v0, d, "v0")
            a1 = np.zeros(d) if v1 is None else _vec(v1, d, "v1")
            diag[0], sup[0], rhs[0] = 2.0 * h[0], h[0], 6.0 * (slope[0] - a0)
            sub[-1], diag[-1], rhs[-1] = h[-1], 2.0 * h[-1], 6.0 * (a1 - slope[-1])
        M = _thomas(sub, diag, sup, rhs)

        # Power-basis coefficients per segment in u = t - t_i: y_i + b u + c u^2 + e u^3.
        hh = h[:, None]
        self._b = slope - hh * (2.0 * M[:-1] + M[1:]) / 6.0
        self._c = M[:-1] / 2.0
        self._e = (M[1:] - M[:-1]) / (6.0 * hh)

    @property
    def duration(self) -> float:
        """Time span covered by the waypoints (s)."""
        return float(self.times[-1] - self.times[0])

    def _locate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        tt = np.clip(np.asarray(t, dtype=np.float64), self.times[0], self.times[-1])
        i = np.clip(np.searchsorted(self.times, tt, side="right") - 1, 0, len(self.times) - 2)
        held = np.asarray(t) != tt
        return i, (tt - self.times[i])[..., None], held[..., None]

    def __call__(self, t: np.ndarray | float) -> np.ndarray:
        """Joint positions at time(s) t: shape t.shape + (d,)."""
        i, u, _ = self._locate(t)
        return self.q[i] + u * (self._b[i] + u * (self._c[i] + u * self._e[i]))

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        """Joint velocities at t (zero where t is outside the span and the spline is held)."""
        i, u, held = self._locate(t)
        v = self._b[i] + u * (2.0 * self._c[i] + 3.0 * u * self._e[i])
        return np.where(held, 0.0, v)

    def acceleration(self, t: np.ndarray | float) -> np.ndarray:
        """Joint accelerations at t (zero outside the span)."""
        i, u, held = self._locate(t)
        return np.where(held, 0.0, 2.0 * self._c[i] + 6.0 * u * self._e[i])

    def peak_velocity(self) -> np.ndarray:
        """Exact max |velocity| per joint over the whole span (d,)."""
        h = np.diff(self.times)[:, None]
        return _peak_abs_velocity(self._b, self._c, self._e, h).max(axis=0)

    def exceeds_velocity(self, limit: np.ndarray | None = None) -> bool:
        """True if any joint's peak speed is above ``limit`` (default ``zu3.VELOCITY``; needs d = 6)."""
        lim = zu3.VELOCITY if limit is None else np.asarray(limit, dtype=np.float64)
        return bool(np.any(self.peak_velocity() > lim + _VEL_TOL))


def _thomas(sub: np.ndarray, diag: np.ndarray, sup: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve a tridiagonal system (diagonally dominant here, so no pivoting is needed)."""
    m = len(diag)
    cp = np.zeros(m)
    dp = np.zeros_like(rhs)
    cp[0] = sup[0] / diag[0]
    dp[0] = rhs[0] / diag[0]
    for i in range(1, m):
        den = diag[i] - sub[i] * cp[i - 1]
        cp[i] = sup[i] / den
        dp[i] = (rhs[i] - sub[i] * dp[i - 1]) / den
    x = np.empty_like(rhs)
    x[-1] = dp[-1]
    for i in range(m - 2, -1, -1):
        x[i] = dp[i] - cp[i] * x[i + 1]
    return x
