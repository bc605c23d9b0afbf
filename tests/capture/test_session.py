"""Live sessions with every node its own process on a real Zenoh bus, recorded to real MCAP files, read
back by mcap's reader, by ``rerun mcap convert`` and, live, by a plain Zenoh subscriber."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader

from capture.bus import free_port
from capture.messages import LOG_TOPICS, Detections, PlannerDecision, RobotCommand, TwinState
from capture.session import SessionConfig, run_session
from twincell.spec import CellSpec

pytestmark = pytest.mark.slow


def _messages(path):
    with open(path, "rb") as f:
        return [(c.topic, m, s) for s, c, m in make_reader(f).iter_messages()]


def _rerun_print(log, tmp_path):
    """``rerun mcap convert`` the log and ``rerun rrd print`` the recording (rerun-sdk's own CLI)."""
    rerun = str(Path(sys.executable).parent / "rerun")
    rrd = tmp_path / "session.rrd"
    subprocess.run([rerun, "mcap", "convert", str(log), "-o", str(rrd)], check=True, capture_output=True, timeout=120)
    subprocess.run([rerun, "rrd", "verify", str(rrd)], check=True, capture_output=True, timeout=120)
    return subprocess.run([rerun, "rrd", "print", str(rrd)], check=True, capture_output=True, text=True,
                          timeout=120).stdout


def test_ground_truth_session_is_recorded_whole_with_provenance(tmp_path):
    log = tmp_path / "gt.mcap"
    summary = run_session(SessionConfig(spec=CellSpec(task="button_press"), episodes=2, record=str(log), ground_truth=True),
                          progress=lambda _: None)
    assert summary["failure"] is None and not summary["interrupted"]
    assert [e["outcome"] for e in summary["episodes"]] == ["success", "success"]
    assert all(code == 0 for code in summary["nodes"].values()), summary["nodes"]
    rec = summary["recorder"]
    assert rec["lost"] == 0 and rec["malformed"] == 0
    assert set(rec["nodes_reported"]) >= {"plant", "twin", "planner"}
    messages = _messages(log)
    # The recorder's own messages (its stats, the robot's description for Foxglove) are not what it received.
    assert [(t, s.name) for t, _, s in messages if t in LOG_TOPICS] == [("/robot_description", "twincell.v1.RobotDescription")]
    messages = [row for row in messages if row[0] not in LOG_TOPICS]
    assert len([t for t, _, _ in messages if not t.endswith("stats/recorder")]) == rec["messages"]
    by_topic = {}
    for topic, m, s in messages:
        by_topic.setdefault(topic.split("/", 2)[2], []).append((m, s))
    # One decision and one command per robot state of the episodes (the last state of each ends it).
    steps = sum(e["steps"] for e in summary["episodes"])
    assert len(by_topic["robot/command"]) == len(by_topic["planner/decision"]) == steps
    assert len(by_topic["robot/state"]) == steps + 2
    twin_seqs = {m.sequence for m, _ in by_topic["twin/state"]}
    for m, schema in by_topic["robot/command"]:
        assert schema.name == "twincell.v1.RobotCommand"
        cmd = RobotCommand.FromString(m.data)
        assert cmd.header.sequence == m.sequence
        refs = {i.topic.split("/", 2)[2]: i.sequence for i in cmd.header.inputs}
        assert refs["twin/state"] in twin_seqs and "robot/state" in refs and "planner/decision" in refs
    decision = PlannerDecision.FromString(by_topic["planner/decision"][5][0].data)
    # The switch distance in force: D_T, or less where the task zone holds (everywhere, by default), and it says so.
    assert 0 < decision.d_t <= 0.29 and decision.task_zone == (decision.d_t < 0.29) and decision.stage >= 1
    # Sequences on every topic run 1..N without a gap.
    for suffix, rows in by_topic.items():
        seqs = [m.sequence for m, _ in rows]
        assert seqs == list(range(1, len(seqs) + 1)), suffix
    with open(log, "rb") as f:
        reader = make_reader(f)
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
        attachments = {a.name for a in reader.iter_attachments()}
    assert json.loads(meta["session"]["config"])["task"] == "button_press"
    assert len(meta["policy"]["sha256"]) == 64 and meta["source"]["revision"]
    assert "twincell.counts" in meta and any(name.endswith(".urdf") for name in attachments)
    printed = _rerun_print(log, tmp_path)
    assert "Transform3D:translation" in printed and "/twincell/cell0/tf" in printed
    # twincell info reads the same log, whole and then truncated (what a killed recorder leaves).
    from replay.info import log_info

    info = log_info(log)
    assert [(e["task"], e["outcome"], e["steps"]) for e in info["episodes"]] == \
        [("button_press", "success", e["steps"]) for e in summary["episodes"]]
    assert info["channels"]["twincell/cell0/robot/command"]["messages"] == steps and info["lost"] == 0
    cut = tmp_path / "cut.mcap"  # cut inside the last chunk: the chunks before it stay whole
    with open(log, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 2, len(chunks)
    cut.write_bytes(log.read_bytes()[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2])
    damaged = log_info(cut)
    assert damaged["damage"] and 0 < damaged["messages"] < info["messages"]


def test_perception_session_live_subscriber_and_bad_payloads(tmp_path):
    """Perception in the loop; a plain Zenoh subscriber decodes the camera with the Foxglove schema while
    the session runs; garbage published onto the command topic is counted and the session goes on."""
    port = free_port()
    log = tmp_path / "live.mcap"
    config = SessionConfig(spec=CellSpec(task="button_press", max_steps=40), episodes=1, record=str(log), port=port, cell="t1")
    result = {}
    thread = threading.Thread(target=lambda: result.update(run_session(config, progress=lambda _: None)))
    thread.start()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    images = []
    time.sleep(1.0)
    session = zenoh.open(conf)
    try:
        sub = session.declare_subscriber("twincell/t1/camera/color",
                                         lambda s: images.append(RawImage.FromString(s.payload.to_bytes())))
        deadline = time.monotonic() + 240
        while not images and time.monotonic() < deadline and thread.is_alive():
            time.sleep(0.1)
        for _ in range(3):
            session.put("twincell/t1/robot/command", b"\xff\x00 not a command")
        thread.join(timeout=300)
        sub.undeclare()
    finally:
        session.close()
    assert not thread.is_alive()
    assert images and images[0].width == 640 and images[0].encoding == "rgb8" and len(images[0].data) == 640 * 480 * 3
    assert result["failure"] is None and result["episodes"][0]["outcome"] in ("success", "overtime")
    counts = result["recorder"]["topics"]["twincell/t1/robot/command"]
    assert counts["malformed"] == 3
    messages = _messages(log)
    twins = [TwinState.FromString(m.data) for topic, m, _ in messages if topic.endswith("twin/state")]
    assert any(i.topic.endswith("perception/detections") for t in twins for i in t.header.inputs)
    assert all(t.target_seen for t in twins[2:])  # from step 2 on: the twin rests on the frame before the newest
    printed = _rerun_print(log, tmp_path)
    assert "/twincell/t1/camera/color" in printed and "Image:" in printed and "Transform3D:translation" in printed


def test_a_dead_node_is_reported_and_the_log_kept(tmp_path):
    log = tmp_path / "dead.mcap"
    pids = {}

    def kill_twin(started):
        pids.update(started)
        threading.Timer(3.0, lambda: os.kill(started["twin"], signal.SIGKILL)).start()

    summary = run_session(SessionConfig(spec=CellSpec(task="pick_place"), episodes=5, record=str(log), ground_truth=True),
                          progress=lambda _: None, on_running=kill_twin)
    assert summary["failure"] and "twin" in summary["failure"]
    # the session stopped with its twin: the episode in flight and the ones after it never finished
    assert len(summary["episodes"]) < 5 and all(e["outcome"] in ("success", "aborted") for e in summary["episodes"])
    assert summary["recorder"] is not None and summary["recorder"]["messages"] > 0
    topics = {t for t, _, _ in _messages(log)}
    assert "twincell/cell0/robot/state" in topics and "twincell/cell0/stats/plant" in topics


def test_ctrl_c_stops_the_session_cleanly_and_record_records_it_alone(tmp_path):
    """``twincell record`` joins a running cell by its router's port; Ctrl-C closes both logs whole."""
    twincell = str(Path(sys.executable).parent / "twincell")
    port = free_port()
    session = subprocess.Popen([twincell, "session", "--task", "pick_place", "--episodes", "30", "--ground-truth",
                                "--record", str(tmp_path / "s.mcap"), "--port", str(port)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (tmp_path / "s.mcap").exists():
            time.sleep(0.2)
        time.sleep(3.0)
        record = subprocess.Popen([twincell, "record", "-o", str(tmp_path / "r.mcap"), "--cell", "cell0",
                                   "--connect", f"tcp/127.0.0.1:{port}", "--topics", "robot/**", "episode", "--json"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(6.0)
        record.send_signal(signal.SIGINT)
        out, err = record.communicate(timeout=60)
        assert record.returncode == 0, err
        session.send_signal(signal.SIGINT)
        s_out, s_err = session.communicate(timeout=120)
    finally:
        for p in (session,):
            if p.poll() is None:
                p.kill()
    assert session.returncode == 130, (s_out, s_err)
    assert "interrupted" in s_out
    rec = json.loads(out.strip().splitlines()[-1])
    assert rec["messages"] > 50 and rec["lost"] == 0
    recorded = _messages(tmp_path / "r.mcap")
    from capture.messages import ROBOT_DESCRIPTION_TOPIC

    assert recorded[0][0] == ROBOT_DESCRIPTION_TOPIC  # the Zu3's URDF opens the file, for Foxglove
    assert {t.split("/", 2)[2] for t, _, _ in recorded[1:]} <= {"robot/state", "robot/command", "episode",
                                                                "stats/recorder"}
    full = _messages(tmp_path / "s.mcap")
    from capture.messages import EpisodeEvent, EpisodeOutcome

    ends = [EpisodeEvent.FromString(m.data) for t, m, _ in full if t.endswith("/episode")]
    assert ends[-1].outcome == EpisodeOutcome.EPISODE_OUTCOME_ABORTED
    # What the standalone recorder got is exactly what the session's recorder got for those messages.
    mine = {(t, m.sequence): m.data for t, m, _ in full if t.endswith("robot/state")}
    assert all(mine[(t, m.sequence)] == m.data for t, m, _ in recorded if t.endswith("robot/state"))


def test_realtime_session_acts_on_the_obstacle_ahead_and_replays_exactly(tmp_path):
    """``--clock realtime``: perception sends each frame's obstacle before it fits the rest, the twin rests
    its robot states on that, the frame -> command path runs under SCHED_FIFO (where the machine allows
    it), and ``twincell verify`` re-runs every core on the log, byte for byte."""
    from twincell.cli import main

    log = tmp_path / "rt.mcap"
    policies = {}

    def running(pids):
        for name, pid in pids.items():
            try:
                policies[name] = os.sched_getscheduler(pid)
            except OSError:
                pass
        policies["cpu_latency"] = _cpu_latency()

    config = SessionConfig(spec=CellSpec(task="button_press", max_steps=40), episodes=1, record=str(log), clock="realtime", port=free_port(), cell="rt")
    summary = run_session(config, progress=lambda _: None, on_running=running)
    assert summary["failure"] is None and summary["recorder"]["lost"] == 0
    messages = _messages(log)
    ahead = [Detections.FromString(m.data) for topic, m, _ in messages if topic.endswith("perception/obstacle")]
    assert ahead and all(d.kind == "obstacle" for a in ahead for d in a.detections)
    assert sum(bool(a.detections) for a in ahead) >= len(ahead) - 1
    twins = [TwinState.FromString(m.data) for topic, m, _ in messages if topic.endswith("twin/state")]
    settled = twins[10:]  # past the first frames, which pay perception's first-call costs
    resting = [t for t in settled if any(i.topic.endswith("perception/obstacle") for i in t.header.inputs)]
    assert len(resting) >= 0.75 * len(settled), (len(resting), len(settled))
    if os.geteuid() == 0:
        assert {policies.get(n) for n in ("perception", "twin", "planner")} == {os.SCHED_FIFO}, policies
        assert policies.get("plant") == os.SCHED_OTHER
    if os.geteuid() == 0 and _cpu_latency() is not None:  # the path's 0 µs wake-up request stood while it ran, then went
        assert policies["cpu_latency"] == 0 and _cpu_latency() > 0
    assert main(["verify", str(log)]) == 0


def _cpu_latency() -> int | None:
    """The CPU wake-up latency (µs) the kernel's PM QoS holds now, or None where it cannot be read."""
    try:
        with open("/dev/cpu_dma_latency", "rb") as f:
            return int.from_bytes(f.read(4), sys.byteorder, signed=True)
    except OSError:
        return None


def test_session_settings_refuse_a_priority_outside_sched_fifo(tmp_path):
    from capture.nodes.base import SessionSettings
    from twincell.errors import ConfigError

    with pytest.raises(ConfigError, match="realtime_priority"):
        SessionSettings(realtime_priority=100)
    with pytest.raises(ConfigError, match="cpu_latency_us"):
        SessionSettings(cpu_latency_us=-2)
    from twincell.cli import main

    assert main(["session", "--task", "pick_place", "--clock", "realtime", "--realtime-priority", "100",
                 "--record", str(tmp_path / "x.mcap")]) == 2
    assert not list(tmp_path.iterdir())  # refused before anything started
