"""The real cell in the message contract and the emulator's world per episode: the safety outcomes appended to
EpisodeOutcome and named as the driver names them, the log saying its world is real, and the emulated
controller laying out a new world (the next seed of its own) each time servo mode is entered, the arm held."""

from __future__ import annotations

import time

import numpy as np
import pytest

from capture.bus import free_port
from capture.messages import OUTCOME_NAMES, SAFETY_OUTCOMES, TOPICS, WORLDS, EpisodeEvent, EpisodeOutcome, SafetyEvent
from capture.nodes.base import SessionSettings
from capture.robots.jaka.driver import OUTCOMES, DriverConfig, JakaDriver
from capture.robots.jaka.emulator import EmulatorConfig, JakaEmulator
from twincell.errors import ConfigError


def test_every_driver_outcome_is_an_episode_outcome_appended_after_the_old_ones():
    old = {"success": 1, "collision": 2, "overtime": 3, "aborted": 4}
    assert {name: int(outcome) for outcome, name in OUTCOME_NAMES.items() if name in old} == old
    assert sorted(SAFETY_OUTCOMES) == sorted(OUTCOMES)
    assert sorted(int(v) for v in SAFETY_OUTCOMES.values()) == list(range(5, 5 + len(OUTCOMES)))
    assert SAFETY_OUTCOMES["watchdog"] == EpisodeOutcome.EPISODE_OUTCOME_WATCHDOG
    assert TOPICS["robot/safety"] is SafetyEvent


def test_a_real_start_event_has_no_seed_on_the_wire():
    start = EpisodeEvent(start=True, task="pick_place", real_world=True, world_json='{"world": "real"}')
    decoded = EpisodeEvent.FromString(start.SerializeToString())
    assert "seed" not in [f.name for f, _ in decoded.ListFields()] and decoded.real_world


def test_settings_say_whether_the_world_is_real_and_refuse_what_a_real_cell_cannot_do():
    simulated = SessionSettings(seeds=(1,))
    assert simulated.world == "simulated" and "robot" not in simulated.to_dict()  # records read as they always have
    real = SessionSettings(seeds=(1,), robot="jaka:127.0.0.1:10001:10000", camera="bus", clock="realtime")
    assert real.world == "real" and SessionSettings.from_dict(real.to_dict()) == real
    assert set(WORLDS) == {"simulated", "real"}
    with pytest.raises(ConfigError, match="realtime"):
        SessionSettings(seeds=(1,), robot="jaka:h:1:2", camera="bus")
    with pytest.raises(ConfigError, match="ground truth"):
        SessionSettings(seeds=(1,), robot="jaka:h:1:2", camera="bus", clock="realtime", source="truth")
    with pytest.raises(ConfigError, match="needs a robot"):
        SessionSettings(seeds=(1,), camera="bus")


def _driver(e: JakaEmulator) -> JakaDriver:
    return JakaDriver(DriverConfig(command_port=e.command_port, state_port=e.state_port, state_timeout=0.5)).start()


def test_the_emulator_lays_out_a_new_world_each_time_servo_mode_is_entered_and_parks_the_plate_between():
    e = JakaEmulator(EmulatorConfig(command_port=free_port(), state_port=free_port(), camera=False,
                                    state_period=0.008, seed=5)).start()
    try:
        d = _driver(e)
        q0 = np.asarray(d.latest_state().state.joints_rad)
        for i in range(1, 11):
            d.command(q0 + np.array([0.02, 0, 0, 0, 0, 0]) * i, True, for_step=i)
            time.sleep(0.05)
        time.sleep(0.2)
        target1 = e.cell.state().target_pose.copy()
        d.close()
        moved = e.joints().copy()
        time.sleep(0.1)
        # Between episodes the plate waits still at the rail's end farther from the TCP.
        parked = np.asarray(e.cell.obstacle.pose.p, float)
        time.sleep(0.1)
        assert abs(parked[1]) == pytest.approx(0.40, abs=1e-3)
        assert np.allclose(np.asarray(e.cell.obstacle.pose.p, float), parked, atol=1e-6)
        d = _driver(e)  # the next episode: servo_move 1 again
        time.sleep(0.1)
        target2 = e.cell.state().target_pose.copy()
        assert [seed for _, seed in e.worlds] == [5, 6]
        assert np.abs(moved - q0).max() > 0.1 and np.abs(e.joints() - moved).max() < 1e-3  # the arm stayed
        assert np.linalg.norm(target2[:3, 3] - target1[:3, 3]) > 1e-3  # the cube was laid out afresh
        assert d.safety_events() == []
        d.close()
    finally:
        e.stop()
    assert e.error is None


def test_the_session_verb_makes_a_real_cell_and_refuses_what_it_cannot_be():
    from capture.robots.jaka.driver import PLANNER_JOINT_SPEED_CAP
    from twincell.verbs.session import session_config_of

    config = session_config_of(["--task", "pick_place", "--robot", "jaka:127.0.0.1", "--camera", "bus"])
    assert config.robot == "jaka:127.0.0.1" and config.camera == "bus" and config.clock == "realtime"
    assert config.world == "real" and config.planner.joint_speed_cap == PLANNER_JOINT_SPEED_CAP
    assert session_config_of(["--task", "pick_place", "--robot", "jaka:h", "--joint-speed-cap", "1.0"]).planner.joint_speed_cap == 1.0
    plain = session_config_of(["--task", "pick_place"])
    assert plain.robot is None and plain.clock == "lockstep" and plain.planner.joint_speed_cap == 0.0
    with pytest.raises(ConfigError, match="--ground-truth"):
        session_config_of(["--task", "pick_place", "--robot", "jaka:127.0.0.1", "--ground-truth"])
    with pytest.raises(ConfigError, match="needs --robot"):
        session_config_of(["--task", "pick_place", "--camera", "bus"])
    with pytest.raises(ConfigError, match="realtime"):
        session_config_of(["--task", "pick_place", "--robot", "jaka:127.0.0.1", "--clock", "lockstep"])
    with pytest.raises(ConfigError, match="KIND:HOST"):
        session_config_of(["--task", "pick_place", "--robot", "ur5:127.0.0.1"])
