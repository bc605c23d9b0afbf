"""The paper's reward (Eqs. 9-16) as a pure function of one step's quantities.

r = α · (R_A + R_O + R_E + R_S0 + R_S1 + R_S2 + R_S3), with
  R_A = λ1 − D_gt in stages 1 and 2 (Eq. 10),
  R_O = −max(0, 1 − D_ro/D_F) for D_ro ∈ [D_F/2, D_F], twice that below D_F/2 (Eq. 11),
  R_E = λ2 + λ3·(λ4 − D_gp) in stage 3 (Eq. 12),
  and the phase rewards −1 collide, +1 arrive, +5 manipulate, +10 finish (Eqs. 13-16), each paid on
  the step its event happens. α is the reward factor of §4.2.3.

Not the paper's: an optional cost per cell step, R_T = −``step_cost`` (default 0). R_A is positive within
λ1 = 0.3 m of the target and R_E positive all through stage 3 (0.3-0.4 a step, 0.1 per metre nearer the goal), so
under γ = 0.95 a policy that waits where it is safe earns nearly what one that finishes does: the hovering
``bench/bench_completion_time.py`` measures.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from planning.stages import StepEvents
from twincell.errors import ConfigError

__all__ = ["RewardConfig", "RewardTerms", "reward_terms", "obstacle_penalty"]


@dataclass(frozen=True)
class RewardConfig:
    """λ1..λ4 of §4.2.1 and the reward factor α. The safety distance D_F of Eq. 11 is a planner
    parameter (``twincell.spec.PlannerParams``): the task zone's switch uses it too."""

    lambda1: float = 0.3
    lambda2: float = 0.3
    lambda3: float = 0.1
    lambda4: float = 1.0
    alpha: float = 1.0
    step_cost: float = 0.0  # R_T, not the paper's (the module's docstring)

    def __post_init__(self) -> None:
        for name in ("lambda1", "lambda2", "lambda3", "lambda4", "alpha"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not value > 0:
                raise ConfigError(f"reward {name} must be a positive number, got {value!r}")
        if not isinstance(self.step_cost, (int, float)) or isinstance(self.step_cost, bool) or \
                not 0 <= self.step_cost < 10:
            raise ConfigError(f"reward step_cost (--step-cost) must be a number in [0, 10) per cell step, got "
                              f"{self.step_cost!r}")


@dataclass(frozen=True)
class RewardTerms:
    r_a: float
    r_o: float
    r_e: float
    r_s0: float
    r_s1: float
    r_s2: float
    r_s3: float
    total: float
    r_t: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def obstacle_penalty(d_ro, d_f: float):
    """R_O (Eq. 11): zero beyond D_F, a linear penalty inside it, doubled inside D_F/2.
    Works on floats and on numpy arrays alike (the vectorised training cell uses arrays)."""
    d_ro = np.asarray(d_ro, dtype=float)
    base = np.maximum(0.0, 1.0 - d_ro / d_f)
    out = np.where(d_ro < 0.5 * d_f, -2.0 * base, np.where(d_ro <= d_f, -base, 0.0))
    return float(out) if out.ndim == 0 else out


def reward_terms(stage, d_gt, d_gp, d_ro, events: StepEvents, d_f: float,
                 config: RewardConfig = RewardConfig()) -> RewardTerms:
    """Every term of Eq. 9 for one step, and their total scaled by α. Scalars give floats; arrays of
    stages, distances and event flags (one entry per environment) give arrays."""
    stage_a = np.asarray(stage)
    if not np.all(np.isin(stage_a, (1, 2, 3))):
        raise ConfigError(f"stage must be 1 (approaching), 2 (manipulating) or 3 (executing), got {stage!r}")
    c = config
    r_a = np.where(stage_a < 3, c.lambda1 - np.asarray(d_gt, dtype=float), 0.0)
    r_o = np.asarray(obstacle_penalty(d_ro, d_f))
    r_e = np.where(stage_a == 3, c.lambda2 + c.lambda3 * (c.lambda4 - np.asarray(d_gp, dtype=float)), 0.0)
    r_s0 = np.where(events.collided, -1.0, 0.0)
    r_s1 = np.where(events.arrived, 1.0, 0.0)
    r_s2 = np.where(events.manipulated, 5.0, 0.0)
    r_s3 = np.where(events.finished, 10.0, 0.0)
    r_t = np.full(np.shape(r_a), -float(c.step_cost))
    total = c.alpha * (r_a + r_o + r_e + r_s0 + r_s1 + r_s2 + r_s3 + r_t)
    terms = (r_a, r_o, r_e, r_s0, r_s1, r_s2, r_s3, total, r_t)
    if total.ndim == 0:
        return RewardTerms(*(float(t) for t in terms))
    return RewardTerms(*terms)
