"""Each reward term of Eqs. 9-16 against values worked out by hand."""

import math

import numpy as np
import pytest

from learn.reward import RewardConfig, obstacle_penalty, reward_terms
from planning.stages import StepEvents, step_events
from twincell.errors import ConfigError

CFG = RewardConfig()  # λ = (0.3, 0.3, 0.1, 1), α = 1
D_F = 0.18


def test_approach_term_is_lambda1_minus_d_gt_in_stages_1_and_2_only():
    assert reward_terms(1, d_gt=0.10, d_gp=0.5, d_ro=1.0, events=StepEvents(), d_f=D_F).r_a == pytest.approx(0.2)
    assert reward_terms(2, d_gt=0.35, d_gp=0.5, d_ro=1.0, events=StepEvents(), d_f=D_F).r_a == pytest.approx(-0.05)
    assert reward_terms(3, d_gt=0.10, d_gp=0.5, d_ro=1.0, events=StepEvents(), d_f=D_F).r_a == 0.0


def test_obstacle_term_has_two_bands_of_d_f():
    assert obstacle_penalty(0.20, 0.18) == 0.0                        # beyond D_F
    assert obstacle_penalty(0.18, 0.18) == pytest.approx(0.0)         # at D_F
    assert obstacle_penalty(0.12, 0.18) == pytest.approx(-(1 - 0.12 / 0.18))      # outer band: -1/3
    assert obstacle_penalty(0.09, 0.18) == pytest.approx(-0.5)        # at D_F/2: outer band, -(1-0.5)
    assert obstacle_penalty(0.06, 0.18) == pytest.approx(-2 * (1 - 0.06 / 0.18))  # inner band: -4/3
    assert obstacle_penalty(0.0, 0.18) == pytest.approx(-2.0)
    assert obstacle_penalty(math.inf, 0.18) == 0.0                    # no obstacle in the cell


def test_executing_term_is_lambda2_plus_lambda3_times_lambda4_minus_d_gp():
    t = reward_terms(3, d_gt=0.0, d_gp=0.25, d_ro=1.0, events=StepEvents(), d_f=D_F)
    assert t.r_e == pytest.approx(0.3 + 0.1 * (1.0 - 0.25))  # 0.375
    assert reward_terms(2, d_gt=0.0, d_gp=0.25, d_ro=1.0, events=StepEvents(), d_f=D_F).r_e == 0.0


def test_phase_rewards_and_total_scaled_by_alpha():
    events = StepEvents(collided=True, arrived=True, manipulated=True, finished=True)
    t = reward_terms(3, d_gt=0.0, d_gp=0.0, d_ro=0.06, events=events, d_f=D_F, config=RewardConfig(alpha=0.5))
    assert (t.r_s0, t.r_s1, t.r_s2, t.r_s3) == (-1.0, 1.0, 5.0, 10.0)
    by_hand = 0.0 + (-4 / 3) + (0.3 + 0.1 * 1.0) + (-1 + 1 + 5 + 10)
    assert t.total == pytest.approx(0.5 * by_hand)


def test_step_cost_is_paid_every_step_scaled_by_alpha_and_absent_by_default():
    """Not the paper's term: -step_cost on every step, in every stage, under α; the default leaves Eq. 9 as it is,
    and a policy header names it only where it is set."""
    from learn.envs import EnvConfig

    stages, d_gt = np.array([1, 2, 3]), np.array([0.1, 0.2, 0.0])
    plain = reward_terms(stages, d_gt, 0.5, 1.0, step_events(stages, stages, False), D_F)
    costly = reward_terms(stages, d_gt, 0.5, 1.0, step_events(stages, stages, False), D_F,
                          RewardConfig(alpha=0.5, step_cost=0.25))
    assert np.array_equal(plain.r_t, np.zeros(3)) and np.allclose(costly.r_t, -0.25)
    assert np.allclose(costly.total, 0.5 * (plain.total - 0.25))
    assert "step_cost" not in EnvConfig().to_dict()["reward"]
    flat = EnvConfig(reward=RewardConfig(step_cost=0.25)).to_dict()
    assert flat["reward"]["step_cost"] == 0.25 and EnvConfig.from_dict(flat).reward.step_cost == 0.25


def test_bad_parameters_are_refused():
    with pytest.raises(ConfigError, match="lambda1"):
        RewardConfig(lambda1=0.0)
    with pytest.raises(ConfigError, match="alpha"):
        RewardConfig(alpha="big")
    with pytest.raises(ConfigError, match="step_cost.*--step-cost"):
        RewardConfig(step_cost=-0.1)
    with pytest.raises(ConfigError, match="stage"):
        reward_terms(4, 0.0, 0.0, 1.0, StepEvents(), D_F)


def test_step_events_are_paid_on_the_step_they_happen():
    e = step_events(1, 2, False)
    assert (e.arrived, e.manipulated, e.collided, e.finished) == (True, False, False, False)
    assert step_events(2, 3, True).manipulated and step_events(2, 3, True).finished
    assert not step_events(2, 2, False, collided=True, collided_before=True).collided  # already collided
    batch = step_events(np.array([1, 2, 3]), np.array([2, 3, 3]), np.array([False, False, True]),
                        np.array([False, True, True]), np.array([False, False, True]))
    np.testing.assert_array_equal(batch.arrived, [True, False, False])
    np.testing.assert_array_equal(batch.manipulated, [False, True, False])
    np.testing.assert_array_equal(batch.collided, [False, True, False])
