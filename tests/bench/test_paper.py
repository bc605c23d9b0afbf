"""The paper report (``bench/paper.py``): an entry is recomputed only when its inputs change, a stale result is
shown as stale, the page carries every entry, Table 2 reads the shipped manifests, and the convergence rule."""

from __future__ import annotations

import copy
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def paper(tmp_path, monkeypatch):
    spec = importlib.util.spec_from_file_location("paper_report", ROOT / "bench" / "paper.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "paper_report", module)  # dataclasses look their module up there
    spec.loader.exec_module(module)
    monkeypatch.setattr(module, "DOCS", tmp_path)
    monkeypatch.setattr(module, "CACHE", tmp_path / "paper")
    monkeypatch.setattr(module, "PAGE", tmp_path / "paper.md")
    return module


def test_an_entry_is_cached_by_its_inputs_and_a_changed_input_makes_it_stale(paper, monkeypatch):
    knob, calls = {"budget": 1000}, []

    def compute(inputs, train=False):
        calls.append(dict(inputs))
        return {"value": inputs["budget"] * 2}

    paper.ENTRIES.clear()
    paper.register("toy", "Toy: a doubled budget", lambda: dict(knob), compute, lambda r, out: f"value {r['value']}")
    toy = paper.ENTRIES["toy"]
    assert paper.status(toy) == "not computed"
    record = paper.run_entry(toy)
    assert record["result"] == {"value": 2000} and record["command"] == "python bench/paper.py --only toy"
    assert paper.status(toy) == "current" and len(calls) == 1
    page = paper.write_page().read_text()
    assert "## Toy: a doubled budget" in page and "value 2000" in page and "Stale" not in page
    knob["budget"] = 5000
    assert paper.status(toy) == "stale"
    page = paper.write_page().read_text()
    assert "value 2000" in page and "**Stale**" in page  # the old result, said to be old
    monkeypatch.setattr("sys.argv", ["paper.py"])
    assert paper.main() == 0 and len(calls) == 2 and paper.cached("toy")["result"] == {"value": 10000}
    assert paper.main() == 0 and len(calls) == 2  # nothing changed: nothing recomputed
    monkeypatch.setattr("sys.argv", ["paper.py", "--only", "toy"])
    assert paper.main() == 0 and len(calls) == 3  # --only reruns it


def test_table2_reads_every_shipped_manifest_and_marks_where_the_paper_is_beaten(paper, tmp_path):
    table2 = paper.ENTRIES["table2"]
    result = table2.compute(table2.inputs())
    adaptive = result["rows"]["adaptive_ppo"]
    assert set(adaptive) == set(paper.TASKS) and all(c["episodes"] == 200 for c in adaptive.values())
    text = table2.render(result, tmp_path)
    assert text.count("| Adaptive PPO |") == 1 and "not trained" not in text  # every cell ships a policy
    missing = copy.deepcopy(result)
    del missing["rows"]["improved_sac"]["cube_push"]
    assert table2.render(missing, tmp_path).split("| Improved SAC")[1].split("\n")[0].endswith("| not trained |")
    beats = sum(c["success_rate"] >= paper.PAPER_TABLE2["adaptive_ppo"][t][0] for t, c in adaptive.items())
    assert text.split("| Adaptive PPO |")[1].split("\n")[0].count("**") == 2 * beats
    assert "python -m learn.ship" in text
    plan = paper.ship_command("ppo", None, "pick_place")
    assert plan[1:] == ["-m", "learn.ship", "--method", "ppo", "--tasks", "pick_place", "--kinematic-steps", "5000000",
                        "--twin-steps", "0"]
    assert paper.ship_command("adaptive_ppo", "plate_2d", "cube_push")[5:11] == ["--tasks", "cube_push", "--obstacle",
                                                                                "plate", "--motion", "2d"]


def test_the_convergence_step_is_where_the_curve_settles_at_its_final_level(paper):
    steps = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
    assert paper.convergence_step(steps, [0, 0.2, 0.5, 0.9, 0.97, 1, 1, 1, 1, 1]) == 5
    assert paper.convergence_step(steps, [0, 0.96, 0.5, 1, 1, 1, 1, 1, 1, 1]) == 4  # a dip after a peak counts
    assert paper.convergence_step([], []) is None


def test_a_training_cell_runs_its_stages_in_order_and_is_cached_by_its_commands(paper, tmp_path, monkeypatch):
    """A two-stage cell (the second continues from the first, as pick_place's twin fine-tune does), evaluated; run
    again it comes from its cache without starting anything."""
    monkeypatch.setattr(paper, "RUNS", tmp_path / "runs")
    stage = ["train", "--task", "button_press", "--steps", "2048", "--n-envs", "16", "--seed", "3"]
    evaluate = ["eval", "--task", "button_press", "--episodes", "2", "--workers", "1"]
    record = paper.train_eval_cell([stage, stage], evaluate)
    assert len(record["train"]) == 2 and "--init" in record["train"][1] and "stage0/policy.policy" in record["train"][1]
    assert record["cell_steps"] >= 2 * 2048 and record["evaluation"]["episodes"] == 2
    import subprocess

    monkeypatch.setattr(subprocess, "run", lambda *a, **k: pytest.fail("a cached cell started a process"))
    assert paper.train_eval_cell([stage, stage], evaluate) == record
    assert paper._cell_hash([stage], evaluate) != paper._cell_hash([stage, stage], evaluate)
    cells = paper._seed_cells()
    assert len(cells) == 5 * len(paper.SEEDS) and len(cells["pick_place@1"][0]) == 2 and len(cells["cube_push@4"][0]) == 1
    assert all(c[1][-1] == "200" for c in cells.values())


def test_a_grid_without_train_shows_its_done_cells_and_goes_stale_as_more_are_done(paper, monkeypatch):
    """Without --train a grid computes nothing: it shows the cells cached so far and names the rest; each cell that is
    done later changes the grid's inputs, so the page marks the part-shown grid stale."""
    stage, evaluate = ["train", "--task", "cube_push", "--steps", "10"], ["eval", "--task", "cube_push"]
    cells = {"a": ([stage + ["--seed", "1"]], evaluate), "b": ([stage + ["--seed", "2"]], evaluate)}
    monkeypatch.setattr(paper, "train_eval_cell", lambda *cell: pytest.fail("a grid without --train trained a cell"))
    empty = paper._grid_inputs(cells)
    assert paper._grid_compute(cells, train=False) == {"cells": {}}
    path = paper.CACHE / paper.CELLS / f"{paper._cell_hash(*cells['a'])}.json"
    path.parent.mkdir(parents=True)
    path.write_text('{"evaluation": {"success_rate": 0.9}}')
    monkeypatch.setattr(paper, "train_eval_cell", lambda *cell: {"evaluation": {"success_rate": 0.9}})
    result = paper._grid_compute(cells, train=False)
    assert list(result["cells"]) == ["a"] and paper._grid_inputs(cells) != empty
    assert "Not trained yet (1 of 2 cells): b" in "\n".join(paper._missing(result, cells))


def test_table4_caches_each_row_and_a_motion_change_reruns_only_that_motion(paper, monkeypatch):
    """Rows are cached one by one as they end (an interrupted run keeps them); changing the 2D cell's key vertices
    reruns the five 2D rows and none of the 1D ones."""
    import types

    calls = []

    def closed_loop(tasks, motions, episodes, seed, ground_truth, folder, progress):
        calls.append((tasks[0], motions[0]))
        return [{"task": tasks[0], "motion": motions[0], "episodes": episodes, "success": 29, "overtime": 1,
                 "collision": 0, "mean_time_s": 9.0, "lost": 0}]

    monkeypatch.setitem(sys.modules, "bench_closed_loop", types.SimpleNamespace(run=closed_loop))
    first = paper._table4_compute(paper._table4_inputs())
    assert len(calls) == 10 and len(first["rows"]) == 10 and first["rows"][0]["success"] == 29
    assert len(paper._table4_inputs()["done"]) == 10
    assert paper._table4_compute(paper._table4_inputs()) == first and len(calls) == 10  # all from the cache
    from twin import distance

    monkeypatch.setitem(distance.ROBOT_VERTICES, "2d", 12)
    paper._table4_compute(paper._table4_inputs())
    assert sorted(calls[10:]) == sorted((t, "2d") for t in paper.TASKS)


def test_the_sweep_varies_one_setting_at_a_time_and_names_each_methods_best(paper):
    cells = paper._sweep_cells()
    base = cells["ppo@paper's"][0][0]
    for name, flags in paper.SWEEP_SETTINGS["ppo"].items():
        stage = cells[f"ppo@{name}"][0][0]
        assert stage == base + flags  # the Table 2 settings but the one swept
    assert "--action" in cells["improved_ppo@paper's"][1] and "--algo" in cells["sac@paper's"][0][0]

    def ev(success):
        return {"evaluation": {"success_rate": success, "collision_rate": 0.0, "overtime_rate": 1 - success}}

    result = {"cells": {f"ppo@{n}": ev(0.5) for n in paper.SWEEP_SETTINGS["ppo"]}}
    result["cells"]["ppo@lr 1e-3"] = ev(0.75)
    result["cells"]["improved_ppo@paper's"] = ev(0.5)  # the rest not trained: no best named
    page = paper._sweep_render(result, paper.CACHE)
    bold = [line for line in page.splitlines() if line.startswith("| success") and "**" in line]
    assert len(bold) == 1 and "**75.0% (0.0%, 25.0%)**" in bold[0] and bold[0].count("**") == 2
    assert "PPO: lr 1e-3, +25.0% over the Table 2 settings" in page
    assert "Improved PPO (Luijckers et al. [26]):" not in page.split("The best of each swept method")[1]
    assert "Not trained yet" in page

    result["cells"]["ppo@lr 1e-3"] = ev(0.5)  # a tie: the Table 2 settings stand
    assert "PPO: the Table 2 settings stand." in paper._sweep_render(result, paper.CACHE)
    result["cells"]["ppo@lr 1e-3"] = ev(0.75)
    for name in ("lr 1e-3", "paper's"):  # 100 episodes each: SE 4.3% and 5.0%, twice the difference's 13.2%
        result["cells"][f"ppo@{name}"]["evaluation"]["success_se"] = 0.043 if name == "lr 1e-3" else 0.05
    assert "PPO: lr 1e-3, +25.0% over" in paper._sweep_render(result, paper.CACHE)
    result["cells"]["ppo@lr 1e-3"]["evaluation"]["success_rate"] = 0.6
    assert ("PPO: the Table 2 settings stand (the best, lr 1e-3, is +10.0%: within twice the standard error of the "
            "difference, 13.2%)") in paper._sweep_render(result, paper.CACHE)
