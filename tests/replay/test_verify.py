"""verify: every core re-run on a real session's log gives the logged bytes; a changed planner, a tampered
command or a damaged file is found, at the right message, and reported in one line."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from capture.logfile import COUNTS_METADATA, LOG_METADATA, LogReader, LogWriter
from capture.messages import PlannerMode, RobotCommand
from replay.logged import LoggedSession
from replay.verify import verify
from twincell.cli import main


def _copy(src: Path, dst: Path, change=None, keep=None) -> None:
    """Write ``src`` again message by message; ``change(topic, sequence, data)`` may return new bytes."""
    reader = LogReader(src)
    meta = {k: v for k, v in reader.metadata().items() if k not in (LOG_METADATA, COUNTS_METADATA)}
    with LogWriter(dst, metadata=meta) as w:
        for m in reader.messages():
            if keep is not None and not keep(m.topic):
                continue
            data = change(m.topic, m.sequence, m.data) if change else m.data
            w.write(m.topic, data if data is not None else m.data, sequence=m.sequence, publish_ns=m.publish_time,
                    log_ns=m.log_time)


def test_every_core_reproduces_the_logged_bytes(session_log, capsys):
    assert main(["verify", str(session_log), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["identical"] is True and report["first_divergence"] is None
    cores = report["cores"]
    assert cores["perception"]["skipped"]  # a ground-truth session has no images
    for name in ("twin", "planner", "plant"):
        assert cores[name]["checked"] > 300 and cores[name]["divergent"] == 0, (name, cores[name])
    assert report["messages_checked"] == sum(c["checked"] for c in cores.values())
    assert report["log_seconds"] == pytest.approx(2 * 160 * 0.05, abs=0.06)


def test_d_t_one_millimetre_larger_diverges_at_the_first_decision(session_log):
    log = LoggedSession(session_log)
    d_t = json.loads(log.metadata["session"]["config"])["planner"].get("d_t", 0.29)
    report = verify(str(session_log), ("twin", "planner", "plant"), {"d_t": d_t + 0.001}, log=log)
    first = report.first_divergence
    assert not report.identical
    assert (first.core, first.topic, first.sequence, first.episode) == ("planner", log.key("planner/decision"), 1, 0)
    assert [f.field for f in first.fields] == ["d_t"] and first.fields[0].delta == pytest.approx(0.001)
    assert report.cores["twin"].divergent == report.cores["plant"].divergent == 0  # fed the logged inputs


def test_a_different_step_size_diverges_at_the_first_step_that_moves(session_log):
    # D_S scales the geometry planner's step and the policy's action alike; a halted arm takes none.
    log = LoggedSession(session_log)
    moving = [m for m in log.ordered("planner/decision") if m.message.mode != PlannerMode.PLANNER_MODE_HALT]
    report = verify(str(session_log), ("planner",), {"d_s": 0.02}, log=log)
    first = report.first_divergence
    assert first.topic == log.key("planner/decision") and first.sequence == moving[0].raw.sequence
    assert any(f.field.startswith("tcp_goal.m[") for f in first.fields), first


def test_a_tampered_command_is_found_where_the_plant_executed_it(session_log, tmp_path):
    log = LoggedSession(session_log)
    commands = log.ordered("robot/command")
    victim = commands[len(commands) // 3].raw.sequence

    def change(topic, sequence, data):
        if topic.endswith("/robot/command") and sequence == victim:
            cmd = RobotCommand.FromString(data)
            cmd.joint_targets[1] += 0.01
            return cmd.SerializeToString(deterministic=True)
        return None

    bad = tmp_path / "tampered.mcap"
    _copy(session_log, bad, change)
    report = verify(str(bad), ("planner", "plant"))
    planner, plant = report.cores["planner"].first, report.cores["plant"].first
    assert (planner.topic, planner.sequence) == (log.key("robot/command"), victim)
    assert planner.fields[0].field == "joint_targets[1]" and planner.fields[0].delta == pytest.approx(0.01)
    # The plant executed the tampered targets: its next robot state moved elsewhere.
    executed_by = [s for s in log.ordered("robot/state") if log.inputs(s.message).get("robot/command") == victim][0]
    assert (plant.topic, plant.sequence) == (log.key("robot/state"), executed_by.raw.sequence)
    assert any(f.field.startswith("joint_positions[") for f in plant.fields)
    assert report.first_divergence == planner  # the command was published first (the log is in receive order)


def test_a_changed_policy_name_is_refused_in_one_line(session_log, capsys):
    assert main(["verify", str(session_log), "--set", "D_X=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "D_T, D_F, D_S" in err


def test_missing_inputs_and_a_truncated_log_are_reported_not_raised(session_log, tmp_path, capsys):
    no_states = tmp_path / "no_states.mcap"
    _copy(session_log, no_states, keep=lambda topic: not topic.endswith("/robot/state"))
    report = verify(str(no_states), ("twin",))
    assert report.first_divergence.kind == "unproduced" and report.first_divergence.sequence == 1

    cut = tmp_path / "cut.mcap"
    data = session_log.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["verify", str(cut), "--cores", "twin,planner"]) == 1
    captured = capsys.readouterr()
    assert "damaged at byte" in captured.err and str(cut) in captured.err
    assert "Traceback" not in captured.err


def test_a_flipped_byte_in_a_chunk_is_named_with_its_offset(session_log, tmp_path, capsys):
    from mcap.reader import make_reader

    with open(session_log, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    middle = chunks[len(chunks) // 2]  # a byte inside a chunk's compressed records
    bad = tmp_path / "flipped.mcap"
    data = bytearray(session_log.read_bytes())
    data[middle.chunk_start_offset + middle.chunk_length // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    assert main(["verify", str(bad), "--cores", "twin,planner,plant"]) == 1
    err = capsys.readouterr().err
    assert "damaged at byte" in err and "Traceback" not in err


def test_a_channel_with_an_unknown_schema_is_named_and_skipped(session_log, tmp_path, capsys):
    from mcap.writer import Writer

    other = tmp_path / "foreign.mcap"
    with open(other, "wb") as f:  # another tool's MCAP: JSON on a twincell key, and no session metadata
        w = Writer(f)
        w.start()
        schema = w.register_schema("acme.Pose", "jsonschema", b"{}")
        channel = w.register_channel("twincell/cell0/robot/state", "json", schema)
        w.add_message(channel, 1, b'{"x": 1}', 1)
        w.finish()
    assert main(["verify", str(other)]) == 2
    assert "no twincell session metadata" in capsys.readouterr().err

    mixed = tmp_path / "mixed.mcap"
    _copy(session_log, mixed)
    log = LoggedSession(mixed)
    assert not log.foreign
    reader = LogReader(session_log)
    meta = {k: v for k, v in reader.metadata().items() if k not in (LOG_METADATA, COUNTS_METADATA)}
    with LogWriter(mixed, metadata=meta) as w:  # the same log plus a channel the contract does not know
        for m in reader.messages():
            w.write(m.topic, m.data, sequence=m.sequence, publish_ns=m.publish_time, log_ns=m.log_time)
        w.write("acme/lidar", b"\x00\x01", sequence=1, publish_ns=1, log_ns=1)
    assert main(["verify", str(mixed), "--cores", "twin"]) == 0
    assert "channel acme/lidar" in capsys.readouterr().err
