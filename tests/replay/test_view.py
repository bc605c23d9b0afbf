"""``twincell view``: a small log the test writes itself becomes a recording that rerun verifies, with
the cell's entities, archetypes and timelines; damaged and foreign files are handled in one line."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from capture.cores.convert import calibration, color_image, depth_image, header, matrix, transforms
from capture.logfile import LogWriter
from capture.messages import (Detection, Detections, EpisodeEvent, EpisodeOutcome, NodeStats, PlannerDecision,
                              PlannerMode, RobotState, SafetyEvent, SceneUpdate, TopicCount, TwinState,
                              UnknownObject, topic_key)
from twincell.errors import ConfigError

RERUN = Path(sys.executable).with_name("rerun")
STEPS = 6          # control steps per episode
EPISODES = 2


def _pose(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def _scene(t: float, obstacle: np.ndarray) -> SceneUpdate:
    from capture.cores.convert import set_pose, stamp

    scene = SceneUpdate()
    e = scene.entities.add()
    e.timestamp.CopyFrom(stamp(t))
    e.frame_id, e.id = "world", "twin/obstacle"
    cube = e.cubes.add()
    set_pose(cube.pose, obstacle)
    cube.size.x, cube.size.y, cube.size.z = 0.1, 0.1, 0.003
    return scene


def write_log(path: Path) -> int:
    """Two short episodes with everything ``view`` draws: 64x48 camera frames, tf, truth against
    perception (with an unknown object), the twin, the planner switching modes, a halt and its clear,
    episode events (the second ends in a collision), a node's stats and one malformed payload."""
    from twin.robot import LINK_PARTS

    rng = np.random.default_rng(3)
    out: list[tuple[str, object]] = []
    for ep in range(EPISODES):
        out.append(("episode", EpisodeEvent(header=header(2 * ep + 1, 0.0, ep), start=True, task="pick_place",
                                            seed=100 + ep, world_json=json.dumps({"obstacle": "plate", "motion": "1d"}))))
        for step in range(STEPS):
            t = step * 0.05
            out.append(("robot/state", RobotState(header=header(step + 1, t, ep), step=step, joint_positions=[0.1 * step] * 6,
                                                  gripper_width=0.05, gripper_open=step < 4, executed_command=step > 0)))
            poses = {name: _pose(0.0, 0.0, 0.05 * i) for i, name in enumerate(LINK_PARTS)}
            poses["camera"] = _pose(0.8, -0.5, 0.5)
            if step % 2 == 0:
                color = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
                depth = rng.uniform(0.3, 1.5, (48, 64)).astype(np.float32)
                depth[:4] = np.nan
                depth[4:8] = 0.0
                k = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
                out += [("camera/color", color_image(color, t)), ("camera/depth", depth_image(depth, t)),
                        ("camera/calibration", calibration(k, 64, 48, t))]
            out.append(("tf", transforms(poses, t)))
            cube, plate = _pose(0.4, 0.0, 0.015), _pose(0.4, -0.3 + 0.01 * step, 0.2)
            out.append(("plant/truth", Detections(header=header(step + 1, t, ep), ground_truth=True, detections=[
                Detection(label="cube", kind="target", pose=matrix(cube), score=1.0),
                Detection(label="plate", kind="obstacle", pose=matrix(plate), score=1.0)])))
            if step % 2 == 0:
                seen = [Detection(label="cube", kind="target", pose=matrix(_pose(0.402, 0.001, 0.015)), score=0.9)]
                if step != 2:      # the plate missed in one frame: its box must go away, not linger
                    seen.append(Detection(label="plate", kind="obstacle", pose=matrix(plate), score=0.8))
                unknown = [UnknownObject(centroid=[0.3, 0.1, 0.05], extent=[0.05, 0.05, 0.1], best_label="cube",
                                         best_score=0.2)] if step == 2 else []
                out.append(("perception/detections", Detections(header=header(step // 2 + 1, t, ep), detections=seen,
                                                                unknown=unknown)))
            if ep == 0 and step == 2:
                out.append(("safety", SafetyEvent(header=header(1, t, ep), halt=True,
                                                  reason="1 unknown object(s) in the workspace")))
            if ep == 0 and step == 4:
                out.append(("safety", SafetyEvent(header=header(2, t, ep), halt=False, reason="workspace clear for 3 frames")))
            twin = TwinState(header=header(step + 1, t, ep), step=step, tcp_pose=matrix(_pose(0.3, 0, 0.3)),
                             target_pose=matrix(cube), grasp_pose=matrix(cube), goal_position=[0.4, 0.2, 0.015],
                             has_obstacle=True, obstacle_pose=matrix(plate), d_ro=math.inf if step == 0 else 0.5 - 0.05 * step,
                             d_gt=0.1, d_gp=0.2, stage=1 if step < 3 else 2, perception_age=math.inf if step == 0 else 0.05)
            out += [("twin/state", twin), ("twin/scene", _scene(t, plate))]
            if step < STEPS - 1:
                mode = (PlannerMode.PLANNER_MODE_HALT if step == 0 else PlannerMode.PLANNER_MODE_GEOMETRY if step < 3
                        else PlannerMode.PLANNER_MODE_RL)
                out.append(("planner/decision", PlannerDecision(
                    header=header(step + 1, t, ep), step=step, mode=mode, stage=twin.stage, d_ro=10.0 if step == 0 else twin.d_ro,
                    d_t=0.29, reward=-0.1 * step, reachable=True,
                    halt_reason="waiting for perception to see the target" if step == 0 else "")))
        outcome = EpisodeOutcome.EPISODE_OUTCOME_SUCCESS if ep == 0 else EpisodeOutcome.EPISODE_OUTCOME_COLLISION
        out.append(("episode", EpisodeEvent(header=header(2 * ep + 2, (STEPS - 1) * 0.05, ep), start=False, task="pick_place",
                                            seed=100 + ep, outcome=outcome, steps=STEPS - 1, duration=(STEPS - 1) * 0.05,
                                            last=ep == EPISODES - 1)))
    out.append(("stats/plant", NodeStats(header=header(1, 0.0, 0), node="plant",
                                         topics=[TopicCount(topic=topic_key("cell0", "robot/state"), published=12)])))
    with LogWriter(path, metadata={"session": {"task": "pick_place", "obstacle": "plate"}}, chunk_size_mb=0.05) as w:
        for i, (suffix, msg) in enumerate(out):
            w.write(topic_key("cell0", suffix), msg.SerializeToString(), sequence=i + 1, publish_ns=10**9 + i * 10**6,
                    log_ns=10**9 + i * 10**6)
        w.write(topic_key("cell0", "robot/state"), b"\xff\xff\xff not a protobuf", sequence=len(out) + 1,
                publish_ns=2 * 10**9, log_ns=2 * 10**9)
    return len(out) + 1


def _parser() -> argparse.ArgumentParser:
    from twincell.cli import build_parser

    return build_parser()


def _view(argv: list[str], capsys) -> tuple[int, str, str]:
    args = _parser().parse_args(["view", *argv])
    code = args.func(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _read_rrd(path: Path) -> tuple[dict[str, set[str]], dict[str, set[str]], list]:
    """(entity → archetypes, entity → timelines, chunks) of the recording in an .rrd file."""
    from rerun.chunk import RrdReader

    archetypes: dict[str, set[str]] = defaultdict(set)
    timelines: dict[str, set[str]] = defaultdict(set)
    chunks = list(RrdReader(path).stream())
    for chunk in chunks:
        entity = chunk.entity_path.lstrip("/")
        for f in chunk.to_record_batch().schema:
            name = (f.metadata or {}).get(b"rerun:archetype")
            if name:
                archetypes[entity].add(name.decode().rsplit(".", 1)[-1])
        timelines[entity].update(chunk.timeline_names)
    return archetypes, timelines, chunks


def _column(chunks, entity: str, component: str, timeline: str = "cell_time") -> list[tuple[float, object]]:
    """(time, value) rows of one component of one entity, sorted by time."""
    rows = []
    for chunk in chunks:
        if chunk.entity_path.lstrip("/") != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        col = next((n for n in names if n.endswith(component)), None)
        if col is None:
            continue
        times = batch.column(timeline).to_pylist()
        for t, v in zip(times, batch.column(col).to_pylist()):
            if v is not None:
                rows.append((t.total_seconds() if hasattr(t, "total_seconds") else t, v))
    return sorted(rows, key=lambda r: r[0])


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    import rerun as rr

    d = tmp_path_factory.mktemp("view")
    log = d / "session.mcap"
    n = write_log(log)
    strict = rr.strict_mode()
    rr.set_strict_mode(True)     # misuse of the rerun API raises here instead of becoming a warning
    try:
        from replay.view import convert

        report = convert(log, d / "out" / "session.rrd")
    finally:
        rr.set_strict_mode(strict)
    return log, n, report


def test_recording_verifies_and_has_the_cells_entities(converted):
    log, n, report = converted
    out = Path(report.output)
    assert out.is_file() and not out.with_name(out.name + ".partial").exists()
    assert report.messages == n and report.damage == []
    verify = subprocess.run([str(RERUN), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr

    archetypes, timelines, _ = _read_rrd(out)
    expected = {
        "world/robot/link_1": {"Boxes3D", "Transform3D"}, "world/robot/finger_left": {"Boxes3D", "Transform3D"},
        "world/camera": {"Transform3D", "Pinhole"}, "world/camera/color": {"EncodedImage"},
        "world/camera/depth": {"DepthImage"}, "world/truth/cube": {"Boxes3D", "Transform3D"},
        "world/perceived/cube": {"Boxes3D", "Transform3D"}, "world/perceived/plate": {"Boxes3D", "Transform3D"},
        "world/perceived/unknown": {"Boxes3D"}, "world/twin/obstacle": {"Boxes3D"},
        "world/twin/tcp": {"Transform3D", "TransformAxes3D"}, "world/twin/goal": {"Points3D"},
        "plots/distance/d_ro": {"Scalars", "SeriesLines"}, "plots/distance/d_t": {"Scalars", "SeriesLines"},
        "plots/reward": {"Scalars"}, "plots/joints": {"Scalars"}, "states/mode": {"StateChange", "StateConfiguration"},
        "states/stage": {"StateChange"}, "states/episode": {"StateChange"}, "events/episode": {"TextLog"},
        "events/safety": {"TextLog"}, "events/planner": {"TextLog"}, "events/log": {"TextLog"},
        "events/nodes": {"TextLog"},
    }
    for entity, kinds in expected.items():
        assert kinds <= archetypes.get(entity, set()), (entity, archetypes.get(entity))
        assert entity in report.entities
    for entity in ("world/camera/color", "plots/distance/d_ro", "events/episode", "world/robot/link_3"):
        assert {"cell_time", "step", "wall_time"} <= timelines[entity], timelines[entity]
    assert not any({"log_time", "log_tick"} & t for t in timelines.values())   # rerun's own clocks are off

    from rerun.chunk import RrdReader

    assert len(RrdReader(out).recordings()) == 1 and RrdReader(out).blueprints()


def test_time_series_events_and_timelines_say_what_happened(converted):
    _, _, report = converted
    _, _, chunks = _read_rrd(Path(report.output))

    d_ro = _column(chunks, "plots/distance/d_ro", "scalars")
    assert len(d_ro) == EPISODES * (STEPS - 1) and max(v[0] for _, v in d_ro) == 1.0   # 10 m (no obstacle) capped at 1 m
    # one session clock, as `twincell explain --at` counts: the second episode starts where the first ended
    times = [t for t, _ in d_ro]
    episode_1 = (STEPS - 1) * 0.05
    assert times == sorted(times) and times[STEPS - 1] == pytest.approx(episode_1)

    texts = _column(chunks, "events/episode", "text")
    levels = [v[0] for _, v in _column(chunks, "events/episode", "level")]
    assert len(texts) == 2 * EPISODES and "collision" in texts[-1][1][0] and levels[-1] == "ERROR"
    assert levels[:3] == ["INFO", "INFO", "INFO"]
    safety = [v[0] for _, v in _column(chunks, "events/safety", "level")]
    assert safety == ["WARN", "INFO"]
    modes = [v[0] for _, v in _column(chunks, "states/mode", "state")]
    assert modes == ["halt", "geometry", "rl", ""] * EPISODES

    steps = sorted(v for c in chunks if c.entity_path == "/plots/reward" and not c.is_static
                   for v in c.to_record_batch().column("step").to_pylist())
    assert steps == [ep * 10_000 + s for ep in range(EPISODES) for s in range(STEPS - 1)]

    # the plate missed in one frame is cleared there, not left standing at its last pose
    cleared = _column(chunks, "world/perceived/plate", "Clear:is_recursive")
    assert [round(t, 3) for t, _ in cleared] == [0.1, round(episode_1 + 0.1, 3)]


def test_cli_json_default_output_and_damaged_log(tmp_path, capsys):
    log = tmp_path / "s.mcap"
    n = write_log(log)
    code, out, err = _view([str(log), "--json"], capsys)
    result = json.loads(out)
    assert code == 0 and result["output"] == str(log.with_suffix(".rrd")) and result["messages"] == n
    assert set(result) >= {"output", "messages", "entities", "seconds"} and "world/camera/color" in result["entities"]
    assert err == ""                                    # no progress bar with --json

    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    code, out, err = _view([str(cut), "-o", str(tmp_path / "cut.rrd"), "--json"], capsys)
    lines = err.strip().splitlines()
    assert code == 0 and len(lines) == 1 and "damaged at byte" in lines[0] and str(cut) in lines[0]
    result = json.loads(out)
    assert 0 < result["messages"] < n and result["damage"][0]["offset"] > 0
    assert subprocess.run([str(RERUN), "rrd", "verify", str(tmp_path / "cut.rrd")], capture_output=True,
                          timeout=60).returncode == 0


def test_a_file_that_is_not_mcap_is_a_config_error(tmp_path):
    from replay.view import convert

    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a log\n")
    with pytest.raises(ConfigError, match="notes.mcap"):
        convert(bad, tmp_path / "x.rrd")
    assert not (tmp_path / "x.rrd").exists() and not (tmp_path / "x.rrd.partial").exists()
    with pytest.raises(ConfigError, match="overwrite"):
        convert(bad, bad)


def test_spawn_without_a_display_is_one_line(tmp_path, capsys, monkeypatch):
    import replay.view as view

    fake = tmp_path / "rerun"
    fake.write_text("#!/bin/sh\necho 'Error: winit EventLoopError: neither WAYLAND_DISPLAY nor DISPLAY is set.' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setattr(view, "_rerun_executable", lambda: str(fake))
    log = tmp_path / "s.mcap"
    write_log(log)
    code, out, err = _view([str(log), "-o", str(tmp_path / "s.rrd"), "--spawn", "--json"], capsys)
    assert code == 1 and json.loads(out)["output"] == str(tmp_path / "s.rrd")
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "could not open the viewer" in lines[0] and "no display" in lines[0]
    assert "Traceback" not in err
