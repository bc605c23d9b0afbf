"""The recorder, the log reader and recovery: real processes on loopback, real MCAP files.

The publisher side runs as a separate process: this file run as a script (see the bottom).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from capture.bus import free_port
from capture.logfile import (LOG_METADATA, LogAttachment, LogDamaged, LogReader, LogWriter,
                             part_path, recover)
from capture.messages import LOG_FORMAT_VERSION, NodeStats, RawImage, RobotState, TopicCount
from capture.recorder import RecorderConfig
from twincell.errors import ConfigError, TwincellError

ROOT = Path(__file__).resolve().parents[2]
CELL = "rectest"
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


# ---------------------------------------------------------------------------------------------- payloads

def state_payload(i: int) -> bytes:
    m = RobotState(step=i)
    m.header.sequence = i + 1
    m.header.stamp = i * 0.05
    return m.SerializeToString()


def image_payload(i: int, width: int = 160, height: int = 120) -> bytes:
    data = bytes((x * 7 + i) % 256 for x in range(width * height * 3))
    return RawImage(width=width, height=height, encoding="rgb8", step=width * 3, data=data).SerializeToString()


MALFORMED = b"\xff\xff\xff\xff"     # a truncated varint: no protobuf message parses it


def publish(port: int, n: int, rate_hz: float, images: int, malformed_at: int) -> None:
    """Publisher process: n robot states (with images every so often), a malformed command in the
    middle, a message on a topic outside the contract, then its NodeStats."""
    from capture.bus import Bus, BusConfig

    bus = Bus(BusConfig(cell=CELL, listen=(), connect=(f"tcp/127.0.0.1:{port}",)), node="testpub")
    bus.announce()
    assert not bus.wait_for_nodes({"recorder"}, timeout=20), "the recorder never appeared"
    state, color = bus.publisher("robot/state"), bus.publisher("camera/color")
    command, custom = bus.publisher("robot/command"), bus.publisher("custom/blob")
    for i in range(n):
        state.put(state_payload(i))
        if images and i % max(1, n // images) == 0:
            color.put(image_payload(i))
        if i == malformed_at:
            command.put(MALFORMED)
            custom.put(b"not protobuf, not ours")
        if rate_hz:
            time.sleep(1.0 / rate_hz)
    stats = NodeStats(node="testpub")
    for key, c in bus.counts.items():
        stats.topics.append(TopicCount(topic=key, published=c.published))
    bus.publisher("stats/testpub").put(stats)
    time.sleep(0.3)
    bus.close()


# ---------------------------------------------------------------------------------------------- processes

def start_recorder(tmp_path: Path, out: Path, *extra: str) -> tuple[subprocess.Popen, int]:
    port = free_port()
    meta = tmp_path / "meta.json"
    meta.write_text(json.dumps({"session": {"task": "pick_place", "episodes": "2"}, "seeds": {"plant": "7"}}))
    urdf = tmp_path / "robot.urdf"
    urdf.write_text("<robot name='jaka_zu3'/>")
    bus = json.dumps({"cell": CELL, "listen": [f"tcp/127.0.0.1:{port}"]})
    proc = subprocess.Popen([sys.executable, "-m", "capture.recorder", "--bus", bus, "-o", str(out),
                             "--metadata", str(meta), "--attach", str(urdf), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)
    line = proc.stderr.readline()
    if "ready" not in line:
        proc.kill()
        pytest.fail(f"recorder did not start: {line}{proc.stderr.read()}")
    return proc, port


def start_publisher(port: int, n: int, rate_hz: float = 0.0, images: int = 0, malformed_at: int = -1):
    return subprocess.Popen([sys.executable, __file__, "--port", str(port), "--n", str(n), "--rate", str(rate_hz),
                             "--images", str(images), "--malformed-at", str(malformed_at)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=ROOT)


def stop(proc: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 30) -> tuple[str, str]:
    try:
        proc.send_signal(sig)
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def key(suffix: str) -> str:
    return f"twincell/{CELL}/{suffix}"


# ---------------------------------------------------------------------------------------------- tests

def test_recorded_bytes_sequences_metadata_and_counts(tmp_path):
    out = tmp_path / "session.mcap"
    recorder, port = start_recorder(tmp_path, out)
    n, images = 300, 10
    try:
        pub = start_publisher(port, n, images=images, malformed_at=n // 2)
        _, err = pub.communicate(timeout=60)
        assert pub.returncode == 0, err
    finally:
        stdout, stderr = stop(recorder)
    assert recorder.returncode == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["files"] == [str(out)]
    assert summary["lost"] == 0 and summary["malformed"] == 1
    assert summary["nodes_reported"] == ["testpub"]
    topics = summary["topics"]
    assert topics[key("robot/state")] == {"received": n, "recorded": n, "lost": 0, "malformed": 0, "published": n}
    assert topics[key("robot/command")]["malformed"] == 1          # counted, and recording went on past it
    assert topics[key("camera/color")]["received"] == topics[key("camera/color")]["published"] == images

    log = LogReader(out)
    assert log.format_version == LOG_FORMAT_VERSION
    states = list(log.messages([key("robot/state")]))
    assert [m.sequence for m in states] == list(range(1, n + 1))
    assert all(m.data == state_payload(i) for i, m in enumerate(states))   # never re-encoded
    assert all(0 < m.publish_time <= m.log_time for m in states)
    assert states[0].schema_name == "twincell.v1.RobotState" and states[0].message_encoding == "protobuf"
    colors = list(log.messages([key("camera/color")]))
    assert [m.data for m in colors] == [image_payload(i) for i in range(0, n, n // images)][:images]
    custom = list(log.messages([key("custom/blob")]))
    assert custom[0].data == b"not protobuf, not ours" and custom[0].message_encoding == "application/octet-stream"
    assert list(log.messages([key("robot/command")]))[0].data == MALFORMED
    assert max(m.sequence for m in log.messages([key("robot/state")])) == n

    # first record after the header: the twincell metadata; then the caller's metadata and the URDF
    records = [r for r, _ in zip(StreamReader(str(out)).records, range(5))]
    assert type(records[0]).__name__ == "Header" and records[0].profile == "twincell"
    assert type(records[1]).__name__ == "Metadata" and records[1].name == LOG_METADATA
    assert records[1].metadata["format_version"] == LOG_FORMAT_VERSION and records[1].metadata["cell"] == CELL
    assert [records[2].name, records[3].name] == ["session", "seeds"]
    assert type(records[4]).__name__ == "Attachment" and records[4].name == "robot.urdf"
    meta = log.metadata()
    assert meta["session"] == {"task": "pick_place", "episodes": "2"}
    assert [(a.name, a.media_type, a.data) for a in log.attachments()] == [
        ("robot.urdf", "application/xml", b"<robot name='jaka_zu3'/>")]
    counts = log.counts()
    assert counts[key("robot/state")] == {"received": n, "in_file": n, "lost": 0, "malformed": 0, "published": n}
    assert counts[key("robot/command")]["malformed"] == 1

    # the recorder's own NodeStats message, and decoding through the log's own schemas
    (stats_msg, stats), = list(log.decoded([key("stats/recorder")]))
    assert {t.topic: t.received for t in stats.topics}[key("robot/state")] == n
    decoded = dict((m.topic, d) for m, d in log.decoded([key("camera/color"), key("robot/command")]))
    assert decoded[key("robot/command")] is None and decoded[key("camera/color")].width == 160

    # mcap's own reader: summary, statistics, indexes, protobuf decoding with the embedded schemas
    from mcap_protobuf.decoder import DecoderFactory

    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        s = reader.get_summary()
        assert s is not None and s.statistics.message_count == sum(1 for _ in log.messages())
        assert len(s.chunk_indexes) >= 1 and len(s.attachment_indexes) == 1 and len(s.metadata_indexes) == 4
        images_seen = [d.width for _, _, _, d in reader.iter_decoded_messages(topics=[key("camera/color")])]
        assert images_seen == [160] * images


class _Backlog:
    """A subscription whose samples are all still queued when the recorder stops: nothing arrives while
    it runs, everything is there once it stops listening (a recorder behind a fast publisher)."""

    def __init__(self, samples: list) -> None:
        self.samples, self.closed = samples, False

    def get(self, timeout=None):
        return self.samples.pop(0) if self.closed and self.samples else None

    def drain(self) -> list:
        out, self.samples = self.samples, []
        return out

    def close(self) -> bool:
        self.closed = True
        return True


def test_what_is_still_queued_when_the_recorder_stops_is_all_written(tmp_path):
    from collections import defaultdict

    from capture.bus import BusConfig, Sample, TopicCounts
    from capture.recorder import Recorder

    samples = [Sample(key("robot/state"), state_payload(i), i + 1, 1000 + i, 2000 + i) for i in range(5)]
    bus = type("QueuedBus", (), {"config": BusConfig(cell=CELL), "counts": defaultdict(TopicCounts),
                                 "subscribe": lambda self, *topics: _Backlog(samples), "announce": lambda self: None})()
    for sample in samples:
        bus.counts[sample.key].received += 1
    summary = Recorder(RecorderConfig(output=tmp_path / "backlog.mcap"), bus).run(lambda: True)
    assert summary.messages == 5 and summary.topics[key("robot/state")]["recorded"] == 5
    assert [m.sequence for m in LogReader(tmp_path / "backlog.mcap").messages([key("robot/state")])] == [1, 2, 3, 4, 5]


def test_sigkill_leaves_readable_chunks_and_recover_rebuilds(tmp_path, capsys):
    out = tmp_path / "killed.mcap"
    recorder, port = start_recorder(tmp_path, out, "--chunk-interval", "0.2")
    pub = start_publisher(port, n=4000, rate_hz=400, images=40)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and sum(1 for _ in LogReader(out, strict=False).messages()) < 300:
            time.sleep(0.2)                      # wait until a few chunks are down, then kill mid-stream
        time.sleep(0.3)
        assert pub.poll() is None, "the publisher should still be publishing"
        stop(recorder, signal.SIGKILL)
    finally:
        stop(pub)
        if recorder.poll() is None:
            recorder.kill()

    with pytest.raises(LogDamaged) as info:
        list(LogReader(out).messages())
    assert str(out) in str(info.value) and "byte" in str(info.value) and "recover" in str(info.value)

    partial = LogReader(out, strict=False)
    got = list(partial.messages([key("robot/state")]))
    assert len(got) > 50
    assert [m.sequence for m in got] == list(range(1, len(got) + 1))     # complete chunks, nothing skipped
    assert all(m.data == state_payload(m.sequence - 1) for m in got)
    assert partial.damage and partial.damage[0].fatal
    assert partial.metadata()["session"]["task"] == "pick_place"        # written before the first chunk

    fixed = tmp_path / "fixed.mcap"
    report = recover(out, fixed)
    assert report.messages == sum(1 for _ in LogReader(out, strict=False).messages())
    assert report.damage_offset == partial.damage[0].offset and report.damaged_chunks == 0
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == report.messages
        assert sum(1 for _ in reader.iter_messages()) == report.messages
    log = LogReader(fixed)                       # strict: the rebuilt file is whole
    assert [m.data for m in log.messages([key("robot/state")])] == [m.data for m in got]
    meta = log.metadata()
    assert meta[LOG_METADATA]["format_version"] == LOG_FORMAT_VERSION
    assert meta["twincell.recovered"]["damage_offset"] == str(report.damage_offset)
    assert [a.name for a in log.attachments()] == ["robot.urdf"]

    # the CLI verb over the same library call
    from twincell.cli import build_parser

    args = build_parser().parse_args(["recover", str(out), "-o", str(tmp_path / "cli.mcap"), "--json"])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == report.messages


def _write_log(path: Path, n: int = 40, **kw) -> list[bytes]:
    import numpy as np

    rng = np.random.default_rng(0)           # sensor-noise-like bytes: zstd cannot shrink them much
    payloads = [RawImage(width=320, height=240, encoding="rgb8", step=960,
                         data=rng.integers(0, 256, 320 * 240 * 3, dtype=np.uint8).tobytes()).SerializeToString()
                for _ in range(n)]
    with LogWriter(path, metadata={"session": {"k": "v"}}, attachments=[LogAttachment("c.json", b"{}", "application/json")],
                   chunk_size_mb=0.5, **kw) as w:
        for i, p in enumerate(payloads):
            w.write(key("camera/color"), p, sequence=i + 1, publish_ns=1000 + i, log_ns=2000 + i)
            if "split_duration_s" in kw:
                time.sleep(0.01)
    return payloads


def test_split_by_size_and_duration_make_complete_files(tmp_path):
    out = tmp_path / "split.mcap"
    payloads = _write_log(out, n=40, split_size_mb=2.0)          # 40 × 230 KB: 9 MB
    parts = sorted(tmp_path.glob("split_*.mcap"))
    assert len(parts) >= 2 and not out.exists() and parts[0] == part_path(out, 0)
    seen = []
    for i, part in enumerate(parts):
        with open(part, "rb") as f:
            reader = make_reader(f)
            s = reader.get_summary()
            assert s is not None and len(s.schemas) == 1 and len(s.channels) == 1
            assert s.statistics.message_count == sum(1 for _ in reader.iter_messages())
        log = LogReader(part)
        meta = log.metadata()
        assert meta[LOG_METADATA]["part"] == str(i) and meta["session"] == {"k": "v"}
        assert [a.name for a in log.attachments()] == ["c.json"]
        assert log.counts()[key("camera/color")]["in_file"] == s.statistics.message_count
        seen += list(log.messages())
    assert [m.sequence for m in seen] == list(range(1, 41)) and [m.data for m in seen] == payloads

    timed = tmp_path / "timed.mcap"
    _write_log(timed, n=30, split_duration_s=0.1)
    assert len(list(tmp_path.glob("timed_*.mcap"))) >= 2
    assert sum(sum(1 for _ in LogReader(p).messages()) for p in tmp_path.glob("timed_*.mcap")) == 30


def test_truncated_and_corrupt_files_give_clear_errors(tmp_path):
    good = tmp_path / "good.mcap"
    _write_log(good, n=40)
    data = good.read_bytes()

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(LogDamaged) as info:
        list(LogReader(cut).messages())
    assert str(cut) in str(info.value) and "truncated" in str(info.value) and 0 < info.value.offset < len(data)

    chunks = [o for o, r in _chunk_offsets(good)]
    flipped = bytearray(data)
    middle = chunks[len(chunks) // 2]
    for i in range(200, 210):
        flipped[middle + i] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(LogDamaged) as info:
        list(LogReader(bad).messages())
    assert info.value.offset == middle and "chunk" in str(info.value)
    report = recover(bad, tmp_path / "fixed.mcap")
    assert report.damaged_chunks == 1 and report.damage_offset == middle
    kept = list(LogReader(tmp_path / "fixed.mcap").messages())
    assert 0 < len(kept) < 40 and len(kept) == report.messages

    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    with pytest.raises(TwincellError, match="not an MCAP file"):
        LogReader(garbage)


def _chunk_offsets(path: Path):
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return [(c.chunk_start_offset, c) for c in s.chunk_indexes]


def test_config_errors_are_clear(tmp_path):
    with pytest.raises(ConfigError, match="strings"):
        LogWriter(tmp_path / "x.mcap", metadata={"seeds": {"plant": 7}})
    with pytest.raises(ConfigError, match="recorder's own"):
        LogWriter(tmp_path / "x.mcap", metadata={"twincell": {"a": "b"}})
    with pytest.raises(ConfigError, match="split size"):
        RecorderConfig(output="x.mcap", split_size_mb=0)
    with pytest.raises(ConfigError, match="unknown recorder config keys"):
        RecorderConfig.from_dict({"output": "x.mcap", "splitsize": 3})
    from twincell.cli import build_parser

    args = build_parser().parse_args(["record", "-o", str(tmp_path / "r.mcap")])
    with pytest.raises(ConfigError, match="--connect"):
        args.func(args)


if __name__ == "__main__":       # the publisher process of these tests
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--n", type=int, required=True)
    ap.add_argument("--rate", type=float, default=0.0)
    ap.add_argument("--images", type=int, default=0)
    ap.add_argument("--malformed-at", type=int, default=-1)
    a = ap.parse_args()
    publish(a.port, a.n, a.rate, a.images, a.malformed_at)


def test_a_signal_never_turns_a_timed_wait_on_the_bus_into_a_hang():
    """A signal that interrupts ``Subscription.get(timeout)`` while another thread holds the GIL (Zenoh's
    callback thread, in a node) must leave a wait that still ends: CPython 3.11's SimpleQueue then waited
    for ever (39 of these 200 waits), which is how a session's recorder lost its SIGTERM. A watchdog
    publishes on the topic to end a wait that hung, so that the test fails instead of hanging."""
    import random
    import threading

    from capture.bus import Bus, BusConfig

    bus = Bus(BusConfig(cell=CELL), node="sigtest")
    sub = bus.subscribe("sigtest/wake")
    wake = bus.publisher("sigtest/wake")
    done = threading.Event()
    waiting_since = [None]

    def hold_the_gil_and_watch() -> None:
        while not done.is_set():
            sum(range(1000))
            began = waiting_since[0]
            if began is not None and time.monotonic() - began > 2.0:
                wake.put(b"the wait hung")
                waiting_since[0] = None

    previous = signal.signal(signal.SIGALRM, lambda *_: None)
    busy = threading.Thread(target=hold_the_gil_and_watch, daemon=True)
    busy.start()
    rng = random.Random(0)
    hung = 0
    try:
        for _ in range(200):
            signal.setitimer(signal.ITIMER_REAL, rng.uniform(0.0, 0.03))
            waiting_since[0] = time.monotonic()
            hung += sub.get(timeout=0.03) is not None
            waiting_since[0] = None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        done.set()
        busy.join()
        sub.close()
        bus.close()
    assert hung == 0, f"{hung} of 200 waits of 0.03 s, each interrupted by a signal, never ended by themselves"


def test_a_recorder_on_an_idle_bus_stops_at_every_sigterm(tmp_path):
    """The session stops its recorder with SIGTERM once the cell is quiet; that stop must never be lost
    (it was, one time in three, before the bus's queue was a queue.Queue)."""
    bus = json.dumps({"cell": CELL, "listen": ["tcp/127.0.0.1:0"]})
    for i in range(6):
        out = tmp_path / f"idle{i}.mcap"
        proc = subprocess.Popen([sys.executable, "-m", "capture.recorder", "--bus", bus, "-o", str(out)], env=ENV,
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stderr.readline().strip() == "recorder: ready"
            time.sleep(0.1 + 0.05 * i)
            proc.send_signal(signal.SIGTERM)
            out_text, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 0
        assert json.loads(out_text.strip().splitlines()[-1])["files"] == [str(out)]
        assert [m.topic for m in LogReader(out).messages()] == [f"twincell/{CELL}/stats/recorder"]  # finished


def test_a_hung_zenoh_close_is_left_behind_not_waited_on():
    import time as _time

    from capture.bus import within

    began = _time.monotonic()
    assert within(0.2, lambda: _time.sleep(3)) is False
    assert _time.monotonic() - began < 1.0
    assert within(2.0, lambda: None) is True


def test_a_session_rebuilds_a_log_its_killed_recorder_left_unfinished(tmp_path):
    from capture.logfile import LogReader, LogWriter
    from capture.messages import RobotState
    from capture.session import _rebuild_if_unfinished

    log = tmp_path / "s.mcap"
    with LogWriter(log, chunk_size_mb=0.001) as w:
        for i in range(1, 201):
            w.write("twincell/c/robot/state", RobotState(step=i).SerializeToString(), sequence=i, publish_ns=i, log_ns=i)
    assert _rebuild_if_unfinished(log, progress=print) is None  # a finished log is left alone
    data = log.read_bytes()
    log.write_bytes(data[: len(data) * 6 // 10])  # the last chunks and the summary never written
    notes: list[str] = []
    note = _rebuild_if_unfinished(log, progress=notes.append)
    assert note and "rebuilt from its complete chunks" in note and notes == [f"session: {note}"]
    steps = [RobotState.FromString(m.data).step for m in LogReader(log).messages()]  # strict: a valid file now
    assert 100 < len(steps) < 200 and steps == list(range(1, len(steps) + 1))
