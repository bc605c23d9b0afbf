"""A fleet of logs: the catalog and ``info`` from a log's summary say what the record-by-record scanner says;
``verify DIR`` verifies a folder in parallel (locally, and on a real Ray head), one line per log, exit
codes by the worst verdict; one log's plant re-run split by episode over processes gives the serial
report."""

from __future__ import annotations

import json
import shutil
import struct
from functools import partial
from pathlib import Path

import pytest

from capture.logfile import COUNTS_METADATA, LOG_METADATA, LogReader, LogWriter
from capture.logfile import reader as reader_module
from capture.logfile.reader import IndexedLog, SummaryUnusable
from capture.messages import EpisodeEvent, RobotCommand
from replay import verify as verify_module
from replay.datasets import catalog
from replay.fleet import LogResult, run_over_logs, select_logs
from replay.info import indexed_info, log_info, scan_info
from replay.verify import verify, verify_logs
from twincell.cli import main

DATASETS = Path(__file__).resolve().parents[2] / "datasets"
GOLDENS = sorted(DATASETS.glob("*.mcap"))


def _rewrite(src: Path, dst: Path, change) -> None:
    """``src`` written again through the recorder's writer; ``change(topic, sequence, data)`` may return new bytes."""
    reader = LogReader(src)
    meta = {k: v for k, v in reader.metadata().items() if k not in (LOG_METADATA, COUNTS_METADATA)}
    with LogWriter(dst, metadata=meta) as w:
        for m in reader.messages():
            data = change(m.topic, m.sequence, m.data)
            w.write(m.topic, m.data if data is None else data, sequence=m.sequence, publish_ns=m.publish_time,
                    log_ns=m.log_time)


def _without_timing(report: dict) -> dict:
    return {k: v for k, v in report.items() if k not in ("seconds", "speed")}


# -- the summary path ------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", GOLDENS, ids=lambda p: p.stem)
def test_the_summary_says_what_the_scanner_says_of_every_golden_log(path):
    fast, scanned = indexed_info(path), scan_info(path)
    assert json.dumps(fast) == json.dumps(scanned)  # same keys, same order, same values
    assert fast["episodes"] and fast["channels"] and not fast["damage"]


def test_the_catalog_is_the_same_either_way_and_reads_only_the_chunks_with_episode_events(monkeypatch):
    assert catalog(DATASETS) == catalog(DATASETS, scan=True)
    opened = []
    real = reader_module._chunk_data
    monkeypatch.setattr(reader_module, "_chunk_data", lambda chunk: opened.append(chunk) or real(chunk))
    path = DATASETS / "pick_place.mcap"
    log = IndexedLog(path)
    episode = {cid for cid, c in log.summary.channels.items() if c.topic.endswith("/episode")}
    holding = [c for c in log.summary.chunk_indexes if set(c.message_index_offsets) & episode]
    assert len(log.summary.chunk_indexes) > len(holding) + 5  # most chunks hold no episode event
    log_info(path, channel_bytes=False)
    assert len(opened) == len(holding)


def test_a_log_without_a_usable_summary_is_scanned_and_reads_the_same(tmp_path, chunk_middle):
    whole = DATASETS / "collision.mcap"
    data = whole.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:chunk_middle(whole)])  # a recorder killed mid-episode: no summary
    bad_summary = tmp_path / "bad_summary.mcap"
    summary_start = struct.unpack_from("<Q", data, len(data) - 28)[0]  # the footer's first field
    assert summary_start < len(data) - 60
    flipped = bytearray(data)
    flipped[len(data) - 60] ^= 0xFF  # inside the summary section: its CRC no longer matches
    bad_summary.write_bytes(bytes(flipped))
    for path, reason in ((cut, "no footer"), (bad_summary, "CRC")):
        with pytest.raises(SummaryUnusable, match=reason):
            IndexedLog(path)
        assert json.dumps(log_info(path)) == json.dumps(scan_info(path))
    assert scan_info(cut)["damage"]
    shutil.copy(whole, tmp_path / "whole.mcap")
    rows = catalog(tmp_path)
    assert rows == catalog(tmp_path, scan=True)
    assert {r["name"]: r["status"] for r in rows}["cut"] == "damaged"


def test_info_and_datasets_list_print_the_same_with_and_without_scan(capsys):
    path = str(DATASETS / "halt_foreign.mcap")
    outputs = []
    for argv in (["info", path, "--json"], ["info", path, "--json", "--scan"],
                 ["datasets", "list", str(DATASETS), "--json"], ["datasets", "list", str(DATASETS), "--json", "--scan"]):
        assert main(argv) == 0
        outputs.append(capsys.readouterr().out)
    assert outputs[0] == outputs[1] and outputs[2] == outputs[3]


# -- run_over_logs ---------------------------------------------------------------------------------------
def test_run_over_logs_keeps_input_order_and_turns_errors_into_one_line(tmp_path):
    notes = tmp_path / "notes.mcap"
    notes.write_text("not a log\n")
    paths = [DATASETS / "cube_push.mcap", notes, tmp_path / "gone.mcap", DATASETS / "drawer_open.mcap"]
    job = partial(log_info, channel_bytes=False)
    seen = []
    results = run_over_logs(paths, job, jobs=2, progress=False, on_result=lambda i, r: seen.append(i))
    assert seen == [0, 1, 2, 3] and [r.path for r in results] == [str(p) for p in paths]
    assert [r.ok for r in results] == [True, False, False, True]
    assert results[0].value == log_info(paths[0], channel_bytes=False)
    assert "is not an MCAP file" in results[1].error and str(notes) in results[1].error
    assert "gone.mcap" in results[2].error and not results[2].unexpected
    assert [r.value for r in run_over_logs(paths, job, jobs=1, progress=False)] == [r.value for r in results]
    [bug] = run_over_logs(["seven"], int, jobs=1, progress=False)  # not a TwincellError: flagged as a bug
    assert bug == LogResult("seven", error="ValueError: invalid literal for int() with base 10: 'seven'",
                            unexpected=True, seconds=bug.seconds)


def test_select_logs_takes_a_file_a_folder_or_a_catalog_query(tmp_path):
    assert select_logs(DATASETS) == GOLDENS
    assert select_logs(DATASETS, ["outcome=collision"]) == [DATASETS / "collision.mcap"]
    assert select_logs(DATASETS / "cube_push.mcap") == [DATASETS / "cube_push.mcap"]


# -- verify DIR --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    """A folder: a golden log, a copy of it with one command tampered with (it must diverge), and a file
    that is not a log."""
    folder = tmp_path_factory.mktemp("fleet")
    golden = DATASETS / "cube_push.mcap"
    shutil.copy(golden, folder / "a_golden.mcap")
    commands = [m.sequence for m in LogReader(golden).messages() if m.topic.endswith("/robot/command")]
    victim = commands[len(commands) // 2]

    def tamper(topic, sequence, data):
        if topic.endswith("/robot/command") and sequence == victim:
            command = RobotCommand.FromString(data)
            command.joint_targets[0] += 0.01
            return command.SerializeToString(deterministic=True)
        return None

    _rewrite(golden, folder / "b_tampered.mcap", tamper)
    (folder / "c_notes.mcap").write_text("these are notes, not a log\n")
    return folder


def test_verify_dir_gives_a_line_per_log_and_exits_on_the_worst(fleet, capsys):
    assert main(["verify", str(fleet), "--cores", "planner,plant", "--jobs", "1", "--json"]) == 1
    batch = json.loads(capsys.readouterr().out)
    assert [r["verdict"] for r in batch["logs"]] == ["identical", "diverged", "unreadable"]
    assert batch["logs"][1]["first_divergence"]["core"] == "planner"
    assert batch["summary"] == {**batch["summary"], "logs": 3, "identical": 1, "diverged": 1, "unreadable": 1,
                                "exit": 1, "jobs": 1, "ray": None}
    # in two processes, forked from this one (warm now: the cores' libraries are loaded)
    assert main(["verify", str(fleet), "--cores", "planner,plant", "--jobs", "2"]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 4, out
    assert out[0].startswith(f"{fleet / 'a_golden.mcap'}: identical")
    assert out[1].startswith(f"{fleet / 'b_tampered.mcap'}: DIVERGED at twincell/cell0/robot/command")
    assert out[2].startswith(f"{fleet / 'c_notes.mcap'}: cannot verify") and "is not an MCAP file" in out[2]
    assert out[3].startswith("3 logs verified") and "1 identical, 1 diverged, 1 unreadable" in out[3]

    # a catalog query: only the logs whose episodes match
    assert main(["verify", str(fleet), "--cores", "planner", "--where", "name=a_golden", "--json"]) == 0
    assert [r["log"] for r in json.loads(capsys.readouterr().out)["logs"]] == [str(fleet / "a_golden.mcap")]
    assert main(["verify", str(fleet), "--cores", "planner", "--where", "status=unreadable", "--json"]) == 2
    assert main(["verify", str(fleet), "--where", "task=no_such_task"]) == 2
    assert "no logs in" in capsys.readouterr().err


@pytest.mark.slow
def test_verify_dir_on_a_ray_head_gives_the_local_results(fleet):
    from replay.fleet import local_ray_head

    paths = select_logs(fleet)
    local = verify_logs(paths, ("planner", "plant"), jobs=1)
    with local_ray_head(num_cpus=2) as address:
        remote = verify_logs(paths, ("planner", "plant"), ray_address=address)
    assert [r.path for r in remote] == [str(p) for p in paths]
    assert [r.error for r in remote] == [r.error for r in local]
    for a, b in zip(local, remote):
        if a.ok:  # the same verdict and counts, and the workers ran under the numerics profile
            assert _without_timing(a.value.to_dict()) == _without_timing(b.value.to_dict())
            assert not any("numerics profile" in w for w in b.value.warnings)


# -- one log's plant, split by episode ------------------------------------------------------------------
def test_the_plant_split_by_episode_gives_the_serial_report(session_log, monkeypatch):
    assert len(log_info(session_log)["episodes"]) == 2
    serial = verify(str(session_log), ("twin", "plant"), workers=1)
    assert serial.identical and serial.cores["plant"].checked > 300
    runs_here = []
    real = verify_module._run_plant_part
    monkeypatch.setattr(verify_module, "_run_plant_part", lambda *a, **k: runs_here.append(a[3]) or real(*a, **k))
    split = verify(str(session_log), ("twin", "plant"), workers=2)
    assert _without_timing(split.to_dict()) == _without_timing(serial.to_dict())
    assert runs_here == []  # every episode ran in a worker, from the carry the log told


def test_a_wrong_guess_of_where_an_episode_starts_is_re_run_and_still_gives_the_serial_report(
        session_log, tmp_path, monkeypatch):
    moved = tmp_path / "moved.mcap"

    def move_second_start(topic, sequence, data):  # the log now says episode 1 began 1 s later
        if topic.endswith("/episode"):
            event = EpisodeEvent.FromString(data)
            if event.start and event.header.episode == 1:
                event.session_start += 1.0
                return event.SerializeToString(deterministic=True)
        return None

    _rewrite(session_log, moved, move_second_start)
    serial = verify(str(moved), ("plant",), workers=1)
    first = serial.first_divergence
    assert (first.core, first.topic.rsplit("/", 1)[1], first.episode) == ("plant", "episode", 1)
    runs_here = []
    real = verify_module._run_plant_part
    monkeypatch.setattr(verify_module, "_run_plant_part", lambda *a, **k: runs_here.append(a[3]) or real(*a, **k))
    split = verify(str(moved), ("plant",), workers=2)
    assert runs_here == [(1,)]  # its guessed start was wrong: episode 1 ran again here, from episode 0's end
    assert _without_timing(split.to_dict()) == _without_timing(serial.to_dict())
