import math

import pytest

from planning.adaptive import Mode, choose_mode


def test_switch_hands_over_to_rl_at_d_t():
    assert choose_mode(0.2901, 0.29) is Mode.GEOMETRY
    assert choose_mode(0.29, 0.29) is Mode.RL  # D_ro ≤ D_T: the policy acts
    assert choose_mode(0.05, 0.29) is Mode.RL
    assert choose_mode(math.inf, 0.29) is Mode.GEOMETRY  # no obstacle in the cell


def test_switch_distance_must_be_positive():
    with pytest.raises(ValueError, match="D_T"):
        choose_mode(0.1, 0.0)
