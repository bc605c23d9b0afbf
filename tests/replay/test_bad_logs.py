"""Every replay verb on a bad log: a truncated file, flipped bytes in a chunk, a channel with an unknown
schema, another tool's MCAP, a file that is not MCAP. Each gets one clear line that names the file and the
offset or the channel; what can be read is read; nothing ends in a traceback."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.writer import Writer

from capture.logfile import COUNTS_METADATA, LOG_METADATA, LogReader
from twincell.cli import main

GOLDEN = Path(__file__).resolve().parents[2] / "datasets" / "collision.mcap"


def _bad(kind: str, directory: Path, middle: int) -> Path:
    data = GOLDEN.read_bytes()
    path = directory / f"{kind}.mcap"
    if kind == "truncated":
        path.write_bytes(data[:middle])
    elif kind == "flipped":
        flipped = bytearray(data)
        flipped[middle] ^= 0xFF
        path.write_bytes(bytes(flipped))
    elif kind == "not-mcap":
        path.write_bytes(b"timestamp,x,y\n0,1,2\n" * 20)
    elif kind == "other-tool":
        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile="ros2")
            schema = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
            channel = w.register_channel("/chatter", "cdr", schema)
            for i in range(5):
                w.add_message(channel, log_time=i, data=b"\x00\x01\x00\x00\x02\x00\x00\x00a\x00", publish_time=i)
            w.finish()
    else:  # unknown-schema: the session's log with its robot states under another tool's schema name
        reader = LogReader(GOLDEN)
        with open(path, "wb") as f:
            w = Writer(f)
            w.start()
            for name, record in reader.metadata().items():
                if name not in (LOG_METADATA, COUNTS_METADATA):
                    w.add_metadata(name, record)
            channels: dict[str, int] = {}
            for m in reader.messages():
                if m.topic not in channels:
                    name = "acme.RobotState" if m.topic.endswith("/robot/state") else m.schema_name
                    channels[m.topic] = w.register_channel(m.topic, "protobuf", w.register_schema(name, "protobuf", b""))
                w.add_message(channels[m.topic], log_time=m.log_time, data=m.data, publish_time=m.publish_time,
                              sequence=m.sequence)
            w.finish()
    return path


# kind -> what stderr must name (besides the file), and the exit code of each verb
CASES = {
    "truncated": ("damaged at byte", {"verify": 1, "whatif": 0, "view": 0, "explain": 0, "info": 0}),
    "flipped": ("damaged at byte", {"verify": 1, "whatif": 0, "view": 0, "explain": 0, "info": 0}),
    "unknown-schema": ("channel twincell/cell0/robot/state has schema 'acme.RobotState'",
                       {"verify": 1, "whatif": 0, "explain": 0, "info": 0}),
    "other-tool": ("no twincell session metadata", {"verify": 2, "whatif": 2, "explain": 2}),
    "not-mcap": ("is not an MCAP file", {"verify": 2, "whatif": 2, "view": 2, "explain": 2, "info": 2}),
}


@pytest.mark.parametrize("kind, verb", [(k, v) for k, (_, verbs) in CASES.items() for v in verbs])
def test_a_bad_log_gets_one_clear_line_and_no_traceback(kind, verb, tmp_path, capsys, chunk_middle):
    words, codes = CASES[kind]
    path = _bad(kind, tmp_path, chunk_middle(GOLDEN))  # damage in the last chunk: the ones before stay whole
    args = {"explain": ["--at", "0.02"], "view": ["-o", str(tmp_path / "out.rrd")], "verify": ["--json"],
            "whatif": ["--json"], "info": ["--json"]}[verb]
    assert main([verb, str(path), *args]) == codes[verb]
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    if verb == "info" and codes[verb] == 0:  # info reports in its output, not on stderr
        import json

        info = json.loads(captured.out)
        assert info["damage"] or any(c["schema"] == "acme.RobotState" for c in info["channels"].values())
        return
    lines = [line for line in captured.err.splitlines() if line.startswith("twincell ")]
    assert any(words in line and str(path) in line for line in lines), captured.err


def test_the_catalog_marks_damaged_logs_and_lists_the_rest(tmp_path, capsys, chunk_middle):
    import shutil

    shutil.copy(GOLDEN, tmp_path / "good.mcap")
    _bad("truncated", tmp_path, chunk_middle(GOLDEN))
    _bad("not-mcap", tmp_path, chunk_middle(GOLDEN))
    assert main(["datasets", "list", str(tmp_path), "--json"]) == 0
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert "good.mcap" in captured.out and "truncated.mcap" in captured.out
