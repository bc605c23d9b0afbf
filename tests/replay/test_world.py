"""A world from a log: the logged-world re-run of a simulated log gives its logged outcomes with the obstacle from
its logged path, perception's sightings smooth into a path, the path goes on along the rail past the log, and an
episode whose world cannot be rebuilt says which and why while the batch goes on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from replay.logged import LoggedSession
from replay.loop import Loop
from replay.world import MIN_SIGHTINGS, WorldNotRebuilt, _smoothed_path, world_of, worlds_of
from twin.obstacle import LoggedPath, rail_bounds, sample_motion
from twincell.cli import main

D_RO_TOLERANCE = 0.02  # m: the logged path is the true centre every 50 ms, linear between (the closed form turns)


def test_the_logged_world_is_the_seeds_world_where_the_log_has_the_truth(session_log):
    log = LoggedSession(session_log, images=False)
    loop = Loop(log.settings)
    for episode in sorted(log.starts):
        world = world_of(log, episode)
        assert world.source == "truth" and not world.real and world.layout_seed == log.starts[episode].seed
        closed = json.loads(log.starts[episode].world_json)["obstacle_motion"]
        from twin.obstacle import ObstacleMotion

        truth = ObstacleMotion(*(tuple(closed[k]) for k in ("start", "velocity", "low", "high")))
        t = np.asarray(world.obstacle.times)
        assert np.abs(world.obstacle.position(t) - truth.position(t)).max() < 1e-6  # SAPIEN poses are float32
        seed_run = loop.run(episode, world.layout_seed, last=False)
        logged_run = loop.run(episode, world.layout_seed, last=False, world=world)
        end = log.ends[episode]
        assert logged_run.outcome == seed_run.outcome == end.outcome
        assert abs(logged_run.steps - end.steps) <= 2
        assert logged_run.min_d_ro == pytest.approx(seed_run.min_d_ro, abs=D_RO_TOLERANCE)


def test_whatif_on_the_logged_world_says_where_its_obstacle_came_from(collision_log, capsys):
    assert main(["whatif", str(collision_log), "--world", "logged", "--set", "D_T=0.29", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    row = report["episodes"][0]
    assert report["world"] == "logged" and row["logged"]["outcome"] == "collision"
    assert row["whatif"]["outcome"] != "collision" and row["whatif"]["rl_steps"] > 0
    assert row["world"]["obstacle_source"] == "truth" and row["world"]["past_log_s"] >= 0.0


def test_perceptions_sightings_smooth_into_the_obstacles_path():
    rng = np.random.default_rng(3)
    motion = sample_motion("2d", rng)
    low, high = rail_bounds("2d")
    times = np.sort(rng.uniform(0.0, 6.0, 70))  # ~12 frames/s, unevenly
    seen = motion.position(times) + rng.normal(0.0, 0.004, (len(times), 3)) * [1, 1, 0]
    path = _smoothed_path(times, seen, 0.05, low, high)
    grid = np.asarray(path.times)
    assert grid[1] - grid[0] == pytest.approx(0.05)
    err = np.linalg.norm(path.position(grid) - motion.position(grid), axis=1)
    assert np.median(err) < 0.003  # below the sightings' own 4 mm (per axis) noise
    assert np.allclose(np.asarray(path.positions)[:, 2], motion.start[2])  # z does not move in 2d


def test_a_path_goes_on_along_its_rail_past_the_log_and_says_how_far():
    low, high = rail_bounds("1d")
    t = np.arange(0.0, 2.0001, 0.05)
    y = 0.20 + 0.08 * t  # at 0.36 m when the log ends, 4 cm short of the rail's end
    path = LoggedPath(tuple(t), tuple((0.40, float(v), 0.18) for v in y), low, high)
    assert path.beyond(1.0) == 0.0 and path.beyond(3.0) == pytest.approx(1.0)
    assert path.position(1.0)[1] == pytest.approx(0.28)
    assert path.position(3.0)[1] == pytest.approx(0.36, abs=1e-9)  # on to 0.40 at 2.5 s, then back
    assert np.allclose(path.velocity_at(1.0), [0, 0.08, 0]) and np.allclose(path.velocity_at(2.9), [0, -0.08, 0])
    with pytest.raises(ValueError, match="increasing"):
        LoggedPath((0.0, 0.0), ((0, 0, 0), (0, 0, 0)), low, high)


def test_an_episode_whose_world_cannot_be_rebuilt_names_itself_and_the_batch_goes_on(session_log):
    log = LoggedSession(session_log, images=False)
    first, second = sorted(log.starts)
    for suffix in ("plant/truth", "perception/detections", "perception/obstacle"):  # the obstacle never seen in ep 1
        for m in log.topics.get(suffix, {}).values():
            if m.message.header.episode == second:
                kept = [d for d in m.message.detections if d.kind != "obstacle"]
                del m.message.detections[:]
                m.message.detections.extend(kept)
    worlds, errors = worlds_of(log)
    assert [w.episode for w in worlds] == [first] and [e.episode for e in errors] == [second]
    assert f"episode {second}" in str(errors[0]) and "seen 0 time(s)" in errors[0].reason
    log.starts[first].task = "juggle"
    with pytest.raises(WorldNotRebuilt, match="unknown task 'juggle'"):
        world_of(log, first)
    assert MIN_SIGHTINGS >= 2


def test_whatif_over_a_folder_prints_each_log_and_one_line_for_a_log_it_cannot_read(tmp_path, capsys):
    import shutil
    from pathlib import Path

    datasets = Path(__file__).resolve().parents[2] / "datasets"
    shutil.copy(datasets / "collision.mcap", tmp_path)
    (tmp_path / "broken.mcap").write_bytes(b"not a log at all")
    assert main(["whatif", str(tmp_path), "--world", "logged", "--set", "D_T=0.29", "--jobs", "1", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["summary"] == {"logs": 2, "failed": 1, "episodes": 1, "changed": 1, "not_rebuilt": 0}
    assert out["errors"][0]["log"].endswith("broken.mcap") and out["errors"][0]["error"]
    assert main(["whatif", str(tmp_path), "--where", "task=pick_place", "--jobs", "1"]) == 0
    text = capsys.readouterr().out
    assert "collision.mcap: logged with" in text and "1 logs, 1 episodes: 0 outcomes changed" in text
