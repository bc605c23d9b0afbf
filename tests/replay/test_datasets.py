"""``twincell datasets``: the catalog over the committed golden episodes and over a folder with damaged
logs, the manifest against the files, and bless (on a tiny declared episode, not the real ones)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from replay import datasets
from replay.datasets import GOLDEN, bless, catalog, filter_rows, load_manifest, show
from twincell.cli import main
from twincell.verbs.session import session_config_of
from twincell.errors import ConfigError

DATASETS = Path(__file__).resolve().parents[2] / "datasets"


def _json(capsys, argv: list[str]):
    code = main(argv)
    return code, json.loads(capsys.readouterr().out)


def test_every_golden_episode_is_there_and_shows_what_it_should():
    rows = {r["name"]: r for r in catalog(DATASETS)}
    assert set(rows) == {g.name for g in GOLDEN}
    for g in GOLDEN:
        row = rows[g.name]
        assert (row["status"], row["manifest"], row["outcome"]) == ("ok", "ok", g.expect), row
        assert row["steps"] and row["steps"] <= int(g.args[g.args.index("--max-steps") + 1])
    tasks = {r["task"] for r in rows.values() if r["outcome"] == "success"}
    assert tasks == {"pick_place", "drawer_open", "light_switch", "button_press", "cube_push"}
    halt = [g for g in GOLDEN if g.halt]
    assert halt and all(rows[g.name]["images"] == "reduced" for g in halt)
    assert any(rows[g.name]["images"] != "none" for g in GOLDEN if not g.halt and g.expect == "success")
    for g in halt:  # the arm halted on the unknown object, and went on once it had gone
        changes = datasets._halts(DATASETS / g.file)
        assert True in changes and False in changes[changes.index(True):]


def test_the_manifest_matches_the_files_and_its_commands_are_the_declared_ones():
    manifest = load_manifest(DATASETS)
    assert set(manifest["episodes"]) == {g.name for g in GOLDEN}
    total = 0
    for g in GOLDEN:
        entry = manifest["episodes"][g.name]
        path = DATASETS / entry["file"]
        assert entry["sha256"] == datasets._sha256(path) and entry["bytes"] == path.stat().st_size
        assert entry["command"] == g.command("datasets") and entry["shows"] == g.shows and entry["images"]
        assert entry["regenerate"] == f"twincell datasets bless datasets --only {g.name}"
        assert path.stat().st_size < 5e6
        total += path.stat().st_size
        config = session_config_of([*g.args, "--record", "x.mcap"])  # the declared arguments still parse
        assert config.episodes == 1 and config.spec.max_steps <= 600
    assert total < 20e6


def test_list_where_and_json(capsys):
    code, rows = _json(capsys, ["datasets", "list", str(DATASETS), "--json"])
    assert code == 0 and len(rows) == len(GOLDEN)
    assert set(datasets.FIELDS) <= set(rows[0])
    code, rows = _json(capsys, ["datasets", "list", str(DATASETS), "--where", "task=pick_place", "--where",
                                "outcome=collision", "--json"])
    assert [r["name"] for r in rows] == ["collision"]
    assert [r["name"] for r in filter_rows(catalog(DATASETS), ["images=none", "task=cube_push"])] == ["cube_push"]
    steps = {r["name"]: r["steps"] for r in catalog(DATASETS)}
    assert [r["name"] for r in filter_rows(catalog(DATASETS), [f"steps={steps['collision']}"])] == ["collision"]
    assert main(["datasets", "list", str(DATASETS)]) == 0
    table = capsys.readouterr().out
    assert all(g.name in table for g in GOLDEN) and "images" in table.splitlines()[0]
    assert main(["datasets", "list", str(DATASETS), "--where", "colour=red"]) == 2
    assert "FIELD one of" in capsys.readouterr().err


def test_show_gives_the_episodes_and_the_manifest_entry(capsys):
    halt = next(g for g in GOLDEN if g.halt)
    code, out = _json(capsys, ["datasets", "show", halt.name, str(DATASETS), "--json"])
    assert code == 0 and out["manifest"]["shows"] == halt.shows and out["episodes"][0]["outcome"] == halt.expect
    assert any(t.endswith("/safety") for t in out["info"]["channels"])
    assert show(halt.file, DATASETS)["name"] == halt.name  # by file name too
    assert main(["datasets", "show", halt.name, str(DATASETS)]) == 0
    text = capsys.readouterr().out
    assert halt.command("datasets") in text and "sha256" in text
    assert main(["datasets", "show", "no_such_log", str(DATASETS)]) == 2
    assert halt.name in capsys.readouterr().err  # the error lists the logs there


def test_a_folder_with_damaged_logs_is_listed_tolerantly(tmp_path, capsys, chunk_middle):
    halt = next(g for g in GOLDEN if g.halt)
    whole = DATASETS / halt.file
    shutil.copy(whole, tmp_path / "whole.mcap")
    data = whole.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[:chunk_middle(whole)])  # a recorder killed mid-episode
    (tmp_path / "stub.mcap").write_bytes(data[:100])
    (tmp_path / "junk.mcap").write_bytes(b"not a log at all\n")
    rows = {r["name"]: r for r in catalog(tmp_path)}
    assert set(rows) == {"whole", "cut", "stub", "junk"}
    assert rows["whole"]["status"] == "ok" and rows["whole"]["outcome"] == halt.expect
    assert rows["whole"]["manifest"] is None  # no manifest in this folder
    cut = rows["cut"]
    assert cut["status"] == "damaged" and cut["damage"] and cut["outcome"] == "unfinished"
    assert (cut["task"], cut["seed"]) == (rows["whole"]["task"], rows["whole"]["seed"])
    assert rows["stub"]["status"] in ("damaged", "unreadable") and rows["junk"]["status"] in ("damaged", "unreadable")
    code, damaged = _json(capsys, ["datasets", "list", str(tmp_path), "--where", "status=damaged", "--json"])
    assert "cut" in {r["name"] for r in damaged} and "whole" not in {r["name"] for r in damaged}
    assert main(["datasets", "show", "cut", str(tmp_path)]) == 0
    assert "damaged at byte" in capsys.readouterr().out
    (tmp_path / "manifest.json").write_text("{ not json")
    with pytest.raises(ConfigError, match="bless"):
        catalog(tmp_path)


def test_a_copy_that_differs_from_its_manifest_entry_is_marked(tmp_path):
    g = next(g for g in GOLDEN if g.expect == "collision")
    shutil.copy(DATASETS / g.file, tmp_path / g.file)
    manifest = load_manifest(DATASETS)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    assert catalog(tmp_path)[0]["manifest"] == "ok"
    with open(tmp_path / g.file, "ab") as f:
        f.write(b"\0")
    assert catalog(tmp_path)[0]["manifest"] == "modified"


def test_bless_refuses_an_unknown_name(tmp_path):
    with pytest.raises(ConfigError, match="no golden episode"):
        bless(tmp_path, session_config_of, only=["nope"])
    assert not (tmp_path / "manifest.json").exists()


@pytest.mark.slow
def test_bless_runs_the_declared_sessions_and_rewrites_the_manifest(tmp_path, monkeypatch):
    tiny = datasets.Golden("tiny", "three steps of Button Press, twin fed by the plant's true poses",
                           ("--task", "button_press", "--ground-truth", "--max-steps", "3"), "overtime")
    other = datasets.Golden("other", "never run here", ("--task", "cube_push"), "success")
    monkeypatch.setattr(datasets, "GOLDEN", (tiny, other))
    (tmp_path / "other.mcap").write_bytes(b"an older golden")
    (tmp_path / "manifest.json").write_text(json.dumps({"format": 1, "episodes": {
        "other": {"file": "other.mcap", "sha256": "stale"}, "gone": {"file": "gone.mcap"}}}))
    lines = []
    result = bless(tmp_path, session_config_of, only=["tiny"], progress=lines.append)
    assert result["blessed"] == ["tiny"] and result["problems"] == {}
    assert lines[0].startswith("[1/1] tiny: twincell session --task button_press") and "overtime" in lines[-1]
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert set(manifest["episodes"]) == {"tiny", "other"}  # the one whose file is gone is dropped
    entry = manifest["episodes"]["tiny"]
    assert entry["sha256"] == datasets._sha256(tmp_path / "tiny.mcap") and entry["outcome"] == "overtime"
    assert entry["steps"] == 3 and entry["images"].startswith("none")  # ground truth: no camera at all
    assert manifest["episodes"]["other"]["sha256"] == datasets._sha256(tmp_path / "other.mcap")  # re-hashed
    assert not list(tmp_path.glob(".*.mcap"))
    [row] = [r for r in catalog(tmp_path) if r["name"] == "tiny"]
    assert (row["outcome"], row["manifest"], row["images"]) == ("overtime", "ok", "none")


@pytest.mark.slow
def test_bless_keeps_the_old_log_when_the_new_one_no_longer_shows_its_outcome(tmp_path, monkeypatch):
    wrong = datasets.Golden("tiny", "expects a success it cannot reach in three steps",
                            ("--task", "button_press", "--ground-truth", "--max-steps", "3"), "success")
    monkeypatch.setattr(datasets, "GOLDEN", (wrong,))
    (tmp_path / "tiny.mcap").write_bytes(b"the blessed log")
    result = bless(tmp_path, session_config_of, progress=lambda _: None)
    assert result["blessed"] == [] and "expected outcome success, got overtime" in result["problems"]["tiny"]
    assert (tmp_path / "tiny.mcap").read_bytes() == b"the blessed log"
    assert not list(tmp_path.glob(".*.mcap"))
