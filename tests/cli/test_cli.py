"""The command line: JSON output shape, and names that are not valid fail with the valid ones listed."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from twincell.cli import main


def test_scripted_json_has_every_task_with_rates(capsys):
    assert main(["scripted", "--task", "all", "--episodes", "2", "--no-obstacle", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["tasks"]) == {"pick_place", "drawer_open", "light_switch", "button_press", "cube_push"}
    for row in report["tasks"].values():
        assert set(row) >= {"success_rate", "collision_rate", "overtime_rate", "mean_steps"}
        assert row["success_rate"] + row["collision_rate"] + row["overtime_rate"] == pytest.approx(1.0)


@pytest.mark.parametrize("args, valid", [
    (["scripted", "--task", "pick"], "pick_place, drawer_open"),
    (["scripted", "--task", "all", "--obstacle", "disc"], "plate, plate-large, bar"),
    (["snapshot", "--motion", "4d"], "1d, 2d, 3d"),
])
def test_unknown_names_fail_with_the_valid_ones(args, valid):
    proc = subprocess.run([sys.executable, "-m", "twincell.cli", *args], capture_output=True, text=True)
    assert proc.returncode == 2
    assert valid in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.render
def test_snapshot_writes_colour_and_depth_pngs(tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "view.png"
    assert main(["snapshot", "--task", "button_press", "--seed", "1", "-o", str(out), "--width", "320", "--height", "240",
                 "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["color"] == str(out) and printed["depth"] == str(tmp_path / "view_depth.png")
    assert (printed["task"], printed["seed"], printed["width"], printed["height"]) == ("button_press", 1, 320, 240)
    with Image.open(out) as colour, Image.open(tmp_path / "view_depth.png") as depth:
        assert colour.size == depth.size == (320, 240)
        assert len(np.unique(np.asarray(colour).reshape(-1, 3), axis=0)) > 50  # a scene, not a blank image


def test_version_is_the_package_version():
    from importlib.metadata import version

    proc = subprocess.run([sys.executable, "-m", "twincell.cli", "--version"], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == f"twincell {version('twincell')}"


def test_a_reader_that_goes_away_is_not_a_traceback():
    """``twincell info LOG --json | head -c 10``: the pipe closes before the output is written."""
    from pathlib import Path

    log = Path(__file__).resolve().parents[2] / "datasets" / "collision.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "twincell.cli", "info", str(log), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # no reader
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141 and b"Traceback" not in err, err.decode()


def test_urdf_verb_writes_the_file(tmp_path, capsys):
    assert main(["urdf", "-o", str(tmp_path / "r.urdf")]) == 0
    assert (tmp_path / "r.urdf").read_text().startswith("<?xml")


def test_eval_in_the_kinematic_cell_names_the_links_its_collisions_hit(capsys):
    """The shipped 3D policy over 60 episodes in the training cell, tested along each step: its collisions are counted
    by link, at least one per collision; --collision-checks or --speed-limit without --kinematic is refused in one line."""
    policy = "learn/policies/scenarios/plate_3d/button_press.policy"
    assert main(["eval", "--task", "button_press", "--obstacle", "plate", "--motion", "3d", "--policy", policy,
                 "--episodes", "60", "--kinematic", "--collision-checks", "4", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    collisions = round(report["collision_rate"] * report["episodes"])
    assert collisions > 0 and sum(report["collision_links"].values()) >= collisions
    assert set(report["collision_links"]) <= {"link_1", "link_2", "link_3", "link_4", "link_5", "link_6",
                                              "gripper_base", "finger_left", "finger_right"}
    proc = subprocess.run([sys.executable, "-m", "twincell.cli", "eval", "--task", "button_press", "--collision-checks",
                           "4", "--speed-limit"], capture_output=True, text=True)
    assert proc.returncode != 0 and "add --kinematic" in proc.stderr and "Traceback" not in proc.stderr
