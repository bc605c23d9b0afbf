"""Regenerate ``docs/paper.md``: the paper's evaluation (§4.2), ours beside the paper's, one entry per table or
figure, each with the command, seeds, budget and code revision that produced it.

    python bench/paper.py                   # recompute every entry whose inputs changed, then write the page
    python bench/paper.py --only table2     # recompute this entry (repeatable), then write the page
    python bench/paper.py --render          # write the page from the cached results, computing nothing
    python bench/paper.py --list [--json]   # the entries, and whether each one's cache is current

An entry is three functions: ``inputs`` (cheap: its parameters, seeds and budgets, and the checksums of the files it
reads, such as the shipped policies' manifests), ``compute`` (the expensive part) and ``render`` (markdown and PNGs).
Its result is cached in ``docs/paper/NAME.json`` with the hash of its inputs, the revision and the date, so a rerun
redoes only what changed; a cached result whose inputs have since changed is still shown, marked stale.

The grids (Fig. 11, the training seeds) train one run per cell, each cached in ``docs/paper/cells/`` as it ends; without
``--train`` a grid shows the cells done so far and names the rest.

Table 2's cells come from the shipped policies' manifests: each is the 200-episode twin evaluation that
``python -m learn.ship`` ran when it shipped the policy (its training command is in the same entry).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import hashlib
import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from learn.ship import eval_flags, shard_flags, twincell_json  # noqa: E402
from learn.shipped import METHODS, method_dir  # noqa: E402
from twincell.paper import FIG11 as PAPER_FIG11  # noqa: E402
from twincell.paper import TABLE2 as PAPER_TABLE2  # noqa: E402
from twincell.paper import TABLE3 as PAPER_TABLE3  # noqa: E402
from twincell.paper import TABLE4 as PAPER_TABLE4  # noqa: E402
from twincell.spec import TASK_NAMES  # noqa: E402

DOCS = ROOT / "docs"
PAGE = DOCS / "paper.md"
CACHE = DOCS / "paper"

TASKS = ("pick_place", "drawer_open", "light_switch", "button_press", "cube_push")  # the paper's column order
assert set(TASKS) == set(TASK_NAMES)
METHOD_NAMES = {"adaptive_ppo": "Adaptive PPO", "ppo": "PPO", "adaptive_sac": "Adaptive SAC", "sac": "SAC",
                "improved_sac": "Improved SAC (Chen et al. [24])", "improved_ppo": "Improved PPO (Luijckers et al. [26])"}


@dataclass(frozen=True)
class Entry:
    name: str
    title: str
    inputs: Callable[[], dict]
    compute: Callable[..., dict]  # (inputs, train) -> result
    render: Callable[[dict, Path], str]


ENTRIES: dict[str, Entry] = {}


def register(name: str, title: str, inputs: Callable[[], dict], compute: Callable[..., dict],
             render: Callable[[dict, Path], str]) -> Entry:
    ENTRIES[name] = Entry(name, title, inputs, compute, render)
    return ENTRIES[name]


# -- what each row trains, and where it ships ------------------------------------------------------------------------
# A row of Table 2 is a method (on the 1D plate), a row of Table 3 a scenario (adaptive PPO); each cell is one shipped
# policy, trained and evaluated by ``python -m learn.ship`` with these arguments (``--train`` ships a missing cell).
TABLE3_NAMES = {"plate-large_1d": "Obstacle plate (20×10 cm)", "bar_1d": "Obstacle bar (5×20 cm)",
                "plate_2d": "2D obstacle", "plate_3d": "3D obstacle"}
_ADAPTIVE = {"default": ["--kinematic-steps", "300000", "--twin-steps", "0"],
             "pick_place": ["--kinematic-steps", "300000", "--twin-steps", "200000"]}
PLAN = {  # (method, scenario) -> task (or "default") -> learn.ship arguments
    ("adaptive_ppo", None): _ADAPTIVE,
    ("ppo", None): {"default": ["--kinematic-steps", "2000000", "--twin-steps", "0"],
                    "button_press": ["--kinematic-steps", "1000000", "--twin-steps", "0"],
                    "pick_place": ["--kinematic-steps", "5000000", "--twin-steps", "0"]},
    ("adaptive_sac", None): {"default": ["--kinematic-steps", "1000000", "--twin-steps", "0"]},
    ("sac", None): {"default": ["--kinematic-steps", "1000000", "--twin-steps", "0"]},
    ("improved_sac", None): {"default": ["--kinematic-steps", "1000000", "--twin-steps", "0"]},
    ("improved_ppo", None): {"default": ["--kinematic-steps", "2000000", "--twin-steps", "0"]},
    **{("adaptive_ppo", scenario): _ADAPTIVE for scenario in TABLE3_NAMES},
    # The 3D policies ship at 1,000,000 steps (the paper finds 3D slower to converge; ours settles by about 100,000 but
    # swings between 64% and 89% training success after; 300,000 with the arm's key vertices was not measured).
    ("adaptive_ppo", "plate_3d"): {**_ADAPTIVE, "default": ["--kinematic-steps", "1000000", "--twin-steps", "0"]},
}


def ship_command(method: str, scenario: str | None, task: str) -> list[str]:
    plan = PLAN[(method, scenario)]
    cell = []
    if scenario is not None:
        obstacle, motion = scenario.rsplit("_", 1)
        cell = ["--obstacle", obstacle, "--motion", motion]
    return [sys.executable, "-m", "learn.ship", "--method", method, "--tasks", task, *cell,
            *plan.get(task, plan["default"])]


def ship_missing(keys: list[tuple[str, str | None]]) -> None:
    """Train, evaluate and ship every planned cell of these rows that has no manifest entry yet (hours: the budgets
    are millions of cell steps); a cell that fails stops the run, and the cells shipped before it stay."""
    for method, scenario in keys:
        have = _manifest(method, scenario)
        for task in TASKS:
            if task not in have:
                cmd = ship_command(method, scenario, task)
                print(f"paper: shipping {method} {scenario or ''} {task}: {' '.join(cmd[1:])}", file=sys.stderr)
                subprocess.run(cmd, cwd=ROOT, check=True)


# -- shared inputs --------------------------------------------------------------------------------------------------
def _sha(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def _manifest_path(method: str, scenario: str | None = None) -> Path:
    return method_dir(method, scenario) / "manifest.json"


def _manifest(method: str, scenario: str | None = None) -> dict:
    path = _manifest_path(method, scenario)
    return json.loads(path.read_text())["policies"] if path.is_file() else {}


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v:.1%}"


def _relative(path: Path) -> str:
    return path.relative_to(DOCS).as_posix()


TABLE2_ROWS = [(m, None) for m in METHODS]
TABLE3_ROWS = [("adaptive_ppo", s) for s in TABLE3_NAMES]


def _row_key(method: str, scenario: str | None) -> str:
    return method if scenario is None else scenario


# -- Tables 2 and 3, Fig. 10: the shipped policies' 200-episode twin evaluations ------------------------------------
def _rows_inputs(rows: list) -> dict:
    return {"manifests": {_row_key(*r): _sha(_manifest_path(*r)) for r in rows}, "episodes": 200,
            "plan": {_row_key(*r): PLAN[r] for r in rows}}


def _rows_compute(rows: list, train: bool) -> dict:
    if train:
        ship_missing(rows)
    out = {}
    for method, scenario in rows:
        cells = {}
        for task, e in _manifest(method, scenario).items():
            ev = e["evaluation"]
            cells[task] = {k: ev[k] for k in ("episodes", "success_rate", "success_se", "collision_rate",
                                               "overtime_rate", "mean_steps", "steps_se")}
            cells[task].update(command=e["command"], cell_steps=e["cell_steps"], wall_clock_s=e["wall_clock_s"],
                               sha256=e["sha256"])
        out[_row_key(method, scenario)] = cells
    return {"rows": out}


def _table(result: dict, names: dict, paper: dict, intro: str, caveat: str) -> str:
    """The rows beside the paper's, how each cell was made, and where ours misses (``caveat``: what a miss means here)."""
    lines = [intro + " The paper's value below ours. **Bold**: at or above the paper's success.", "",
             "| | " + " | ".join(TASKS) + " |", "|---|" + "---|" * len(TASKS)]
    misses, absent = [], []
    for key, name in names.items():
        cells = result["rows"].get(key, {})
        row, theirs = [], []
        for task in TASKS:
            p = paper[key][task]
            theirs.append(f"paper {p[0]:.1%} ({p[2]:.1f})")
            c = cells.get(task)
            if c is None:
                row.append("not trained")
                continue
            steps = "–" if c["mean_steps"] is None else f"{c['mean_steps']:.1f}"
            text = f"{c['success_rate']:.1%} ± {c['success_se']:.1%} ({steps})"
            if c["success_rate"] >= p[0]:
                text = f"**{text}**"
            else:
                misses.append(f"{name} on {task}: {c['success_rate']:.1%} against the paper's {p[0]:.1%}")
            row.append(text)
        if not cells:
            absent.append(name)
        lines.append(f"| {name} | " + " | ".join(row) + " |")
        lines.append("| | " + " | ".join(theirs) + " |")
    lines += ["", "How each cell was made (its manifest entry; the policies ship under `learn/policies/`):", ""]
    for key, name in names.items():
        for task in TASKS:
            c = result["rows"].get(key, {}).get(task)
            if c:
                lines.append(f"- {name}, {task}: {c['cell_steps']:,} cell steps, {c['wall_clock_s']:.0f} s of training; "
                             f"`{c['command']}`")
    lines += ["", "Where ours misses the paper's: " + ("; ".join(misses) if misses else "nowhere among the cells trained") + ".",
              caveat]
    if absent:
        lines.append(f"Not trained yet: {', '.join(absent)} (`python bench/paper.py --only ENTRY --train` ships the "
                     "missing cells of the rows this project trains with the budgets in `bench/paper.py`'s PLAN).")
    return "\n".join(lines)


def _table2_render(result: dict, out: Path) -> str:
    return _table(result, METHOD_NAMES, PAPER_TABLE2, "Table 2: success ± SE (mean completion steps of the successful "
                  "episodes), 200 fresh-seed episodes per cell in the SAPIEN twin, 1D plate.",
                  "A baseline's miss means our version of it is weaker than the paper's own, so that cell's comparison is "
                  "not yet a fair one; the budgets in the commands above are below the paper's 5M steps.")


def _table3_render(result: dict, out: Path) -> str:
    return _table(result, TABLE3_NAMES, PAPER_TABLE3, "Table 3: adaptive PPO trained and evaluated in each scenario; "
                  "success ± SE (mean completion steps), 200 fresh-seed episodes per cell in the SAPIEN twin.",
                  "Each miss is adaptive PPO's own, not a baseline's: `docs/learning.md` says what it is and what was "
                  "tried.")


def _fig10_render(result: dict, out: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = [m for m in METHOD_NAMES if result["rows"].get(m)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    width = 0.8 / max(len(methods), 1)
    for ax, key, label in ((axes[0], "collision_rate", "(a) collision rate"), (axes[1], "overtime_rate", "(b) overtime rate")):
        for k, method in enumerate(methods):
            values = [result["rows"][method].get(t, {}).get(key, np.nan) for t in TASKS]
            ax.bar(np.arange(len(TASKS)) + k * width, values, width, label=METHOD_NAMES[method].split(" (")[0])
        ax.set_xticks(np.arange(len(TASKS)) + width * (len(methods) - 1) / 2, TASKS, rotation=15, fontsize=8)
        ax.set_title(label)
        ax.set_ylim(0, None)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    png = out / "fig10.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    lines = [f"![Fig. 10]({_relative(png)})", "", "| method | task | collision | overtime |", "|---|---|---|---|"]
    for method in methods:
        for task in TASKS:
            c = result["rows"][method].get(task)
            if c:
                lines.append(f"| {METHOD_NAMES[method]} | {task} | {_pct(c['collision_rate'])} | {_pct(c['overtime_rate'])} |")
    return "\n".join(lines)


def _grid(name: str, title: str, rows: list, render) -> None:
    register(name, title, lambda: _rows_inputs(rows), lambda inputs, train=False: _rows_compute(rows, train), render)


_grid("table2", "Table 2: success and completion steps of the six methods", TABLE2_ROWS, _table2_render)
_grid("fig10", "Fig. 10: collision and overtime rates per method and task", TABLE2_ROWS, _fig10_render)
_grid("table3", "Table 3: adaptive PPO on the large plate, the bar, 2D and 3D motion", TABLE3_ROWS, _table3_render)


# -- Figs. 9 and 13: learning curves --------------------------------------------------------------------------------
CONVERGENCE = ("the first logged step from which the training success rate (last 100 episodes) stays within 5 points "
               "of its final level (the mean of the last tenth of the curve)")


def _curve_files(rows: list) -> dict[str, Path]:
    files = {}
    for method, scenario in rows:
        for task in TASKS:
            path = method_dir(method, scenario) / f"{task}_learning_curve.csv"
            if path.is_file():
                files[f"{_row_key(method, scenario)}/{task}"] = path
    return files


def convergence_step(steps: list[float], success: list[float]) -> float | None:
    """``CONVERGENCE`` on one curve."""
    if not steps:
        return None
    tail = success[-max(1, len(success) // 10):]
    final = sum(tail) / len(tail)
    for i in range(len(steps)):
        if all(abs(v - final) <= 0.05 for v in success[i:]):
            return steps[i]
    return steps[-1]


def _curves_compute(rows: list) -> dict:
    curves = {}
    for key, path in _curve_files(rows).items():
        with open(path) as f:
            data = list(csv.DictReader(f))
        steps = [float(r["cell_steps"]) for r in data]
        success = [float(r["success_rate"]) for r in data]
        curves[key] = {"steps": steps, "success": success, "return": [float(r["mean_return"]) for r in data],
                       "converged_at": convergence_step(steps, success), "final": success[-1] if success else None}
    return {"curves": curves}


def _curves_render(result: dict, out: Path, names: dict, png_name: str, label: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = result["curves"]
    if not curves:
        return "No learning curve is shipped yet (curves ship beside the policies of the rows this project trains)."
    colours = {row: f"C{i}" for i, row in enumerate(names)}  # one colour a row in every panel
    fig, axes = plt.subplots(1, len(TASKS), figsize=(16, 3.4), sharey=True)
    for ax, task in zip(axes, TASKS):
        for key, c in sorted(curves.items()):
            row, t = key.split("/")
            if t != task:
                continue
            line, = ax.plot([s / 1e6 for s in c["steps"]], c["success"], label=names[row].split(" (")[0],
                            color=colours[row])
            if c["converged_at"] is not None:
                i = c["steps"].index(c["converged_at"])
                ax.plot([c["converged_at"] / 1e6], [c["success"][i]], "o", color=line.get_color(), markersize=7,
                        markeredgecolor="black", zorder=3)
        ax.set_title(task, fontsize=9)
        ax.set_xlabel("cell steps (M)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("training success (last 100 episodes)")
    labels = {}
    for ax in axes:
        for handle, text in zip(*ax.get_legend_handles_labels()):
            labels.setdefault(text, handle)
    fig.legend(list(labels.values()), list(labels), loc="lower right", fontsize=7)
    fig.tight_layout()
    png = out / png_name
    fig.savefig(png, dpi=110)
    plt.close(fig)
    lines = [f"![{label}]({_relative(png)})", "", f"Convergence step (the dots): {CONVERGENCE}.", "",
             "| row | task | budget (cell steps) | converged at | final training success |", "|---|---|---|---|---|"]
    for key, c in sorted(curves.items()):
        row, task = key.split("/")
        lines.append(f"| {names[row]} | {task} | {c['steps'][-1]:,.0f} | {c['converged_at']:,.0f} | {_pct(c['final'])} |")
    return "\n".join(lines)


def _curves(name: str, title: str, rows: list, names: dict, png: str, label: str) -> None:
    register(name, title, lambda: {"curves": {k: _sha(p) for k, p in _curve_files(rows).items()}, "rule": CONVERGENCE},
             lambda inputs, train=False: _curves_compute(rows),
             lambda result, out: _curves_render(result, out, names, png, label))


_curves("fig9", "Fig. 9: learning curves with the convergence step", TABLE2_ROWS, METHOD_NAMES, "fig9.png", "Fig. 9")
_curves("fig13", "Fig. 13: learning curves of the scenarios", TABLE3_ROWS, TABLE3_NAMES, "fig13.png", "Fig. 13")


# -- grids of trainings: Fig. 11 (the reward factor) and the training seeds -----------------------------------------
# Each cell is `twincell train` then `twincell eval` in a run folder of its own; its result (the evaluation and the
# training's summary) is cached in docs/paper/cells/HASH.json by the hash of its two commands, so an interrupted
# grid resumes where it stopped and a rerun trains only the cells whose commands changed.
CELLS = "cells"
RUNS = ROOT / "runs" / "paper"


def _cell_hash(stages: list[list[str]], evaluate: list[str]) -> str:
    return hashlib.sha256(json.dumps([stages, evaluate]).encode()).hexdigest()[:16]


def eval_planner() -> dict:
    """The planner defaults an evaluation without planner flags runs on (when the policy is asked rests on them): a
    cell records them, since its cache key is its commands and the defaults may change under them."""
    from planning.adaptive import TASK_ZONE, ZONE_FLOOR

    return {"task_zone": TASK_ZONE, "zone_floor": ZONE_FLOOR}


def train_eval_cell(stages: list[list[str]], evaluate: list[str]) -> dict:
    """One cell: each ``twincell train ARGS`` stage in a run folder of its own (a later stage continues from the one
    before, ``--init``), then ``twincell eval ARGS --policy`` of the last (all with --json)."""
    key = _cell_hash(stages, evaluate)
    path = CACHE / CELLS / f"{key}.json"
    if path.is_file():
        return json.loads(path.read_text())

    def call(args: list[str]) -> dict:
        print(f"paper: twincell {' '.join(args)}", file=sys.stderr)
        return twincell_json(args + ["--json"], cwd=ROOT)

    commands, summaries, policy = [], [], None
    for k, stage in enumerate(stages):
        run = RUNS / key / f"stage{k}"
        args = stage + (["--init", str(policy)] if policy else []) + ["-o", str(run)]
        summaries.append(call(args))
        commands.append(" ".join(["twincell", *args]))
        policy = run / "policy.policy"
    evaluation = call(evaluate + ["--policy", str(policy)])
    record = {"train": commands, "eval": " ".join(["twincell", *evaluate]), "revision": _revision(),
              "planner": eval_planner(),
              "cell_steps": sum(s["cell_steps"] for s in summaries),
              "wall_clock_s": round(sum(s["wall_clock_s"] for s in summaries), 1),
              "evaluation": {k: evaluation[k] for k in ("episodes", "success_rate", "success_se", "collision_rate",
                                                        "overtime_rate", "mean_steps", "steps_se")}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1) + "\n")
    return record


def _method_flags(method: str) -> list[str]:
    return [*METHODS[method], "--task-zone", "0", *shard_flags(method)]


# Fig. 11: pick_place success against the reward factor α for each method this project trains. The grid and the
# budgets are chosen so that the figure fits in a few hours of the 2-core machine: 4 values of α over the paper's
# [0.5, 1.2]; each method's Table 2 budget in the kinematic cell, capped at 1M steps; 100 twin episodes a cell.
FIG11_ALPHAS = (0.5, 0.8, 1.0, 1.2)
FIG11_EPISODES = 100
FIG11_STEPS = {"adaptive_ppo": 300_000, "ppo": 1_000_000, "adaptive_sac": 1_000_000, "sac": 1_000_000,
               "improved_sac": 1_000_000, "improved_ppo": 1_000_000}


def _fig11_cells() -> dict[str, tuple[list[str], list[str]]]:
    cells = {}
    for method, steps in FIG11_STEPS.items():
        mode = eval_flags(method)
        for alpha in FIG11_ALPHAS:
            cells[f"{method}@{alpha}"] = (
                [["train", "--task", "pick_place", *_method_flags(method), "--steps", str(steps), "--seed", "0",
                  "--reward-factor", str(alpha)]],
                ["eval", "--task", "pick_place", *mode, "--episodes", str(FIG11_EPISODES)])
    return cells


def _cell_done(stages: list[list[str]], evaluate: list[str]) -> bool:
    return (CACHE / CELLS / f"{_cell_hash(stages, evaluate)}.json").is_file()


def _grid_inputs(cells: dict) -> dict:
    # Which cells are done is an input: a grid shown part-trained goes stale as more of its cells are trained.
    return {"cells": {k: _cell_hash(*v) for k, v in cells.items()}, "done": sorted(k for k, v in cells.items()
                                                                                  if _cell_done(*v))}


def _grid_compute(cells: dict, train: bool) -> dict:
    """The grid's cells: with ``train`` every one (training those not done, hours), else the done ones only."""
    return {"cells": {k: train_eval_cell(*v) for k, v in cells.items() if train or _cell_done(*v)}}


def _missing(result: dict, cells: dict) -> list[str]:
    missing = [k for k in cells if k not in result["cells"]]
    return [] if not missing else [
        "", f"Not trained yet ({len(missing)} of {len(cells)} cells): {', '.join(missing)}; "
            "`python bench/paper.py --only ENTRY --train` trains them (each cell is cached as it ends)."]


def _fig11_render(result: dict, out: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.8))
    misses: list[str] = []  # a cell under the bottom of the paper's range for its method
    lines = ["| method | " + " | ".join(f"α = {a}" for a in FIG11_ALPHAS) + " | paper's range |",
             "|---|" + "---|" * (len(FIG11_ALPHAS) + 1)]
    for method in FIG11_STEPS:
        values = [result["cells"].get(f"{method}@{a}", {}).get("evaluation", {}).get("success_rate")
                  for a in FIG11_ALPHAS]
        name = METHOD_NAMES[method].split(" (")[0]
        ax.plot(FIG11_ALPHAS, values, marker="o", label=name)
        paper = PAPER_FIG11.get(method)
        lines.append(f"| {METHOD_NAMES[method]} | " + " | ".join(_pct(v) for v in values) +
                     f" | {f'{paper[0]:.1%}–{paper[1]:.1%}' if paper else '–'} |")
        short = [f"α = {a} {_pct(v)}" for a, v in zip(FIG11_ALPHAS, values) if paper and v is not None and v < paper[0]]
        if short:
            misses.append(f"{name} ({', '.join(short)}; paper from {paper[0]:.1%})")
    ax.set_xlabel("reward factor α")
    ax.set_ylabel("pick_place success")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = out / "fig11.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    budgets = ", ".join(f"{METHOD_NAMES[m].split(' (')[0]} {n:,}" for m, n in FIG11_STEPS.items())
    return "\n".join([f"![Fig. 11]({_relative(png)})", "",
                      f"pick_place, {FIG11_EPISODES} twin episodes a cell, trained in the kinematic cell only, seed 0; "
                      f"budgets (cell steps): {budgets}. The paper trained 5M steps a cell.", "", *lines, "",
                      "Where ours misses the paper's range: " + ("; ".join(misses) if misses else "nowhere") + ".",
                      *_missing(result, _fig11_cells())])


register("fig11", "Fig. 11: pick_place success across the reward factor α", lambda: _grid_inputs(_fig11_cells()),
         lambda inputs, train=False: _grid_compute(_fig11_cells(), train), _fig11_render)


# Seeds: adaptive PPO retrained by each task's manifest command with 4 more training seeds (the shipped one is seed 0),
# each evaluated on the same 200 episodes as the shipped policy.
SEEDS = (1, 2, 3, 4)


def _seed_cells() -> dict[str, tuple[list[str], list[str]]]:
    cells = {}
    for task in TASKS:
        for seed in SEEDS:
            # the manifest's recipe with another seed: pick_place's twin fine-tune too
            stages = [["train", "--task", task, "--backend", "kinematic", "--steps", "300000", "--seed", str(seed),
                       "--task-zone", "0"]]
            if task == "pick_place":
                stages.append(["train", "--task", task, "--backend", "twin", "--steps", "200000", "--seed", str(seed),
                               "--task-zone", "0"])
            cells[f"{task}@{seed}"] = (stages, ["eval", "--task", task, "--episodes", "200"])
    return cells


def _planners_said(cells: dict, shipped: dict) -> str:
    """Which planner defaults the evaluations ran on (a cell records them since 2026-12-24; before, the task zone was
    0.15 m with D_F as its floor)."""
    def said(p: dict | None) -> str:
        return ("task zone 0.15 m, floor D_F (0.18 m)" if p is None
                else f"task zone {p['task_zone']} m, floor {p['zone_floor']} m")

    by: dict[str, list[str]] = {}
    for name, cell in cells.items():
        by.setdefault(said(cell.get("planner")), []).append(name)
    for task, entry in shipped.items():
        ev = entry.get("evaluation", {})
        by.setdefault(said(ev if "zone_floor" in ev else None), []).append(f"{task} shipped")
    return "Evaluated on the planner's defaults of their day: " + "; ".join(
        f"{p}: {', '.join(sorted(names))}" for p, names in sorted(by.items())) + "."


def _seeds_render(result: dict, out: Path) -> str:
    shipped = _manifest("adaptive_ppo")
    lines = ["Adaptive PPO trained by each task's manifest recipe (300k cell steps in the kinematic cell; pick_place "
             "then 200k in the twin) with another training seed, each evaluated on the same 200 twin episodes as the "
             "shipped policy, which is the seed-0 draw.", "",
             "| task | shipped (seed 0) | " + " | ".join(f"seed {k}" for k in SEEDS) + " | mean | min | max | paper |",
             "|---|---|" + "---|" * (len(SEEDS) + 4)]
    short = []
    for task in TASKS:
        values = [result["cells"].get(f"{task}@{k}", {}).get("evaluation", {}).get("success_rate") for k in SEEDS]
        ours = shipped.get(task, {}).get("evaluation", {}).get("success_rate")
        draws = [v for v in [ours, *values] if v is not None]
        if len(draws) < 1 + len(SEEDS):  # a row's mean, min and max are over all its seeds or not shown
            draws = []
        mean = sum(draws) / len(draws) if draws else None
        paper = PAPER_TABLE2["adaptive_ppo"][task][0]
        if mean is not None and mean < paper:
            short.append(f"{task} (mean {mean:.1%}, paper {paper:.1%})")
        lines.append(f"| {task} | {_pct(ours)} | " + " | ".join(_pct(v) for v in values) +
                     f" | {_pct(mean)} | {_pct(min(draws) if draws else None)} | {_pct(max(draws) if draws else None)} "
                     f"| {paper:.1%} |")
    revisions = sorted({c.get("revision", "not recorded") for c in result["cells"].values()})
    lines += ["", f"Cells trained at revision {', '.join(revisions)}." if revisions else ""]
    lines += ["", _planners_said(result["cells"], shipped)]
    lines += ["", "Where the mean over seeds falls short of the paper: " + (", ".join(short) if short else "nowhere") +
              (" (of the tasks whose seeds are all trained)" if len(result["cells"]) < len(_seed_cells()) else "") + "."]
    return "\n".join(lines + _missing(result, _seed_cells()))


register("seeds", "Seed variance: adaptive PPO over 5 training seeds", lambda: _grid_inputs(_seed_cells()),
         lambda inputs, train=False: _grid_compute(_seed_cells(), train), _seeds_render)


# The baselines' sweep: the obvious hyper-parameters of each baseline, one at a time from its Table 2 settings, on
# drawer_open (both PPO baselines fall about 30 points short of the paper there, and its runs are the quickest of the
# tasks where they do), 1M cell steps in the kinematic cell, seed 0, each evaluated on 100 twin episodes. The best is
# the highest success; it beats the Table 2 settings only by more than twice the standard error of the difference.
SWEEP_TASK = "drawer_open"
SWEEP_STEPS = 1_000_000
SWEEP_EPISODES = 100
SWEEP_SETTINGS = {"ppo": {"paper's": [], "lr 1e-3": ["--learning-rate", "1e-3"], "lr 1e-4": ["--learning-rate", "1e-4"],
                          "entropy 0.01": ["--ent-coef", "0.01"], "rollout 20480": ["--rollout", "20480"]},
                  "sac": {"paper's": [], "lr 1e-3": ["--learning-rate", "1e-3"], "lr 1e-4": ["--learning-rate", "1e-4"],
                          "entropy 0.01": ["--ent-coef", "0.01"]}}
SWEEP_METHODS = {"improved_ppo": "ppo", "ppo": "ppo", "sac": "sac"}  # method -> its learner's settings (cheapest first)


def _sweep_cells() -> dict[str, tuple[list[str], list[str]]]:
    cells = {}
    for method, learner in SWEEP_METHODS.items():
        for name, flags in SWEEP_SETTINGS[learner].items():
            cells[f"{method}@{name}"] = (
                [["train", "--task", SWEEP_TASK, *_method_flags(method), "--steps", str(SWEEP_STEPS), "--seed", "0",
                  *flags]],
                ["eval", "--task", SWEEP_TASK, *eval_flags(method), "--episodes", str(SWEEP_EPISODES)])
    return cells


def _sweep_render(result: dict, out: Path) -> str:
    lines = [f"Each baseline's obvious hyper-parameters, one at a time from its Table 2 settings (PPO: learning rate "
             f"3e-4 decaying to 0, no entropy bonus, a rollout of 10,240 transitions; SAC: learning rate 3e-4, entropy "
             f"tuned to its target): {SWEEP_TASK}, {SWEEP_STEPS:,} cell steps in the kinematic cell, seed 0, "
             f"{SWEEP_EPISODES} twin episodes a cell. Success (collision, overtime); **bold**: the method's best "
             "(ties go to the Table 2 settings), which beats them only by more than twice the standard error of the "
             "difference.", ""]
    verdicts = []
    for method, learner in SWEEP_METHODS.items():
        names = list(SWEEP_SETTINGS[learner])
        cells = {n: result["cells"].get(f"{method}@{n}", {}).get("evaluation") for n in names}
        done = {n: e["success_rate"] for n, e in cells.items() if e}
        best = max(done, key=lambda n: (done[n], n == "paper's")) if len(done) == len(names) else None
        row = ["not trained" if e is None else
               f"{_pct(e['success_rate'])} ({_pct(e['collision_rate'])}, {_pct(e['overtime_rate'])})"
               for e in cells.values()]
        lines += [f"| {METHOD_NAMES[method]} | " + " | ".join(names) + " |", "|---|" + "---|" * len(names),
                  "| success | " + " | ".join(f"**{t}**" if n == best else t for n, t in zip(names, row)) + " |", ""]
        if best is not None:
            gain = done[best] - done["paper's"]
            # a gain inside twice the standard error of the difference is noise at this many episodes
            noise = 2 * math.hypot(cells[best].get("success_se", 0.0), cells["paper's"].get("success_se", 0.0))
            verdicts.append(f"{METHOD_NAMES[method]}: " + (
                "the Table 2 settings stand" if best == "paper's" else
                f"{best}, {gain:+.1%} over the Table 2 settings" if gain > noise else
                f"the Table 2 settings stand (the best, {best}, is {gain:+.1%}: within twice the standard error of "
                f"the difference, {noise:.1%})"))
    lines.append("The best of each swept method: " + ("; ".join(verdicts) if verdicts else "none swept in full yet") + ".")
    return "\n".join(lines + _missing(result, _sweep_cells()))


register("sweep", "The baselines' hyper-parameter sweep", lambda: _grid_inputs(_sweep_cells()),
         lambda inputs, train=False: _grid_compute(_sweep_cells(), train), _sweep_render)


# -- Table 4: closed loop with perception in the loop ---------------------------------------------------------------
# Each row (a task in a motion: 30 live episodes, minutes) is cached in docs/paper/table4_rows/HASH.json by its own
# inputs as it ends, so an interrupted run keeps its rows and a change to one motion's cell reruns that motion's rows.
TABLE4_MOTIONS = ("1d", "2d")
TABLE4_ROWS = "table4_rows"


def _table4_rows() -> dict[tuple[str, str], dict]:
    """Each row's inputs, by (task, motion)."""
    from dataclasses import asdict

    from twin.distance import ROBOT_VERTICES
    from twincell.spec import PlannerParams

    policies = _manifest("adaptive_ppo")
    # The row's policy file (not the manifest: re-evaluating one task's entry leaves the other rows standing), the
    # robot's key vertices and the session's planner settings are inputs: when the policy takes over rests on them.
    return {(task, motion): {"policy": policies.get(task, {}).get("sha256"), "episodes": 30, "seed": 0, "task": task,
                             "motion": motion,
                             "robot_vertices": ROBOT_VERTICES[motion], "planner": asdict(PlannerParams()),
                             "command": f"python bench/bench_closed_loop.py --episodes 30 --tasks {task} --motions {motion}"}
            for task in TASKS for motion in TABLE4_MOTIONS}


def _table4_row_path(row_inputs: dict) -> Path:
    return CACHE / TABLE4_ROWS / f"{_hash(row_inputs)}.json"


def _table4_inputs() -> dict:
    rows = _table4_rows()
    return {"rows": {f"{t} {m}": _hash(r) for (t, m), r in rows.items()},
            "done": sorted(f"{t} {m}" for (t, m), r in rows.items() if _table4_row_path(r).is_file())}


def _table4_compute(inputs: dict, train: bool = False) -> dict:
    """Every row not cached yet, one live session of 30 episodes each (about an hour for the ten)."""
    import tempfile

    sys.path.insert(0, str(ROOT / "bench"))
    from bench_closed_loop import run as closed_loop

    rows = []
    for (task, motion), row_inputs in _table4_rows().items():
        path = _table4_row_path(row_inputs)
        if not path.is_file():
            with tempfile.TemporaryDirectory(prefix="paper_table4_") as folder:
                (r,) = closed_loop([task], [motion], row_inputs["episodes"], row_inputs["seed"], False, Path(folder),
                                   progress=lambda row: print(f"  {row['task']} {row['motion']}: "
                                                              f"{row['success']}/{row['episodes']}", file=sys.stderr))
            row = {k: r[k] for k in ("task", "motion", "episodes", "success", "overtime", "collision", "mean_time_s",
                                     "lost")}
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"inputs": row_inputs, "revision": _revision(),
                                        "computed_at": datetime.date.today().isoformat(), "row": row}, indent=1) + "\n")
        rows.append(json.loads(path.read_text()))
    return {"rows": [r["row"] for r in rows], "revisions": sorted({r["revision"] for r in rows})}


def _table4_render(result: dict, out: Path) -> str:
    from planning.adaptive import TASK_ZONE

    lines = ["Live sessions on the Zenoh bus, lockstep, perception of 640×480 noisy frames in the loop, the shipped 1D "
             f"policies with the planner's defaults (`twincell.spec.PlannerParams`: the task zone {TASK_ZONE} m, "
             "everywhere in reach); 30 episodes a row. The paper's is its physical cell.", "",
             "| task | motion | success | overtime | collision | mean time (s) | paper: success, overtime, collision, time |",
             "|---|---|---|---|---|---|---|"]
    misses = []
    for r in result["rows"]:
        p = PAPER_TABLE4[(r["task"], r["motion"])]
        ok = r["success"] >= p[0]
        slower = r["mean_time_s"] is not None and r["mean_time_s"] > p[3]
        if not ok:
            misses.append(f"{r['task']} {r['motion']} success {r['success']}/30 (paper {p[0]})")
        if slower:
            misses.append(f"{r['task']} {r['motion']} time {r['mean_time_s']} s (paper {p[3]})")
        success = f"**{r['success']}/{r['episodes']}**" if ok else f"{r['success']}/{r['episodes']}"
        lines.append(f"| {r['task']} | {r['motion'].upper()} | {success} | {r['overtime']}/{r['episodes']} | "
                     f"{r['collision']}/{r['episodes']} | {r['mean_time_s']} | {p[0]}/30, {p[1]}/30, {p[2]}/30, {p[3]} |")
    lines += ["", "Where ours misses the paper's: " + ("; ".join(misses) if misses else "nowhere") + "."]
    if result.get("revisions"):
        lines += ["", f"Rows computed at revision {', '.join(result['revisions'])}, each cached in `docs/paper/"
                      f"{TABLE4_ROWS}/` by its inputs (the task's policy file, the episodes and seed, the task and motion, "
                      "the robot's key vertices, the planner's settings: D_T, D_F, D_S, the task zone and its floor)."]
    return "\n".join(lines)


register("table4", "Table 4: the closed loop with perception, 1D and 2D", _table4_inputs, _table4_compute, _table4_render)


# -- Fig. 8: the BO study ---------------------------------------------------------------------------------------------
FIG8 = ("tuning_params.png", "tuning_metrics.png", "tuning_objective.png")


def _fig8_inputs() -> dict:
    return {"files": {name: _sha(DOCS / name) for name in (*FIG8, "tuning.md")}}


def _fig8_compute(inputs: dict, train: bool = False) -> dict:
    missing = [n for n, sha in inputs["files"].items() if sha is None]
    if missing:
        raise SystemExit(f"paper: fig8 needs {missing} in docs/ (written by `twincell tune ... --report docs`)")
    return {"plots": list(FIG8)}


def _fig8_render(result: dict, out: Path) -> str:
    return "\n".join(["The training-based BO study of `docs/tuning.md` (its command, trials and budget are there), as it "
                      "stands; `twincell tune --show STUDY --report docs` redraws it from its journal.", ""] +
                     [f"![{name}]({name})" for name in result["plots"]])


register("fig8", "Fig. 8: the BO study of D_T, D_F and D_S", _fig8_inputs, _fig8_compute, _fig8_render)


# -- the runner -----------------------------------------------------------------------------------------------------
def _hash(inputs: dict) -> str:
    return hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]


def _revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                               text=True).stdout.strip()
        return rev + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cached(name: str) -> dict | None:
    path = CACHE / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def status(e: Entry) -> str:
    record = cached(e.name)
    if record is None:
        return "not computed"
    return "current" if record["inputs_hash"] == _hash(e.inputs()) else "stale"


def run_entry(e: Entry, train: bool = False) -> dict:
    inputs = e.inputs()
    print(f"paper: computing {e.name} ...", file=sys.stderr)
    record = {"name": e.name, "inputs": inputs, "inputs_hash": _hash(inputs), "revision": _revision(),
              "computed_at": datetime.date.today().isoformat(), "command": f"python bench/paper.py --only {e.name}",
              "result": e.compute(inputs, train)}
    CACHE.mkdir(parents=True, exist_ok=True)
    path = CACHE / f"{e.name}.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    tmp.replace(path)  # a killed run leaves the old result, never half of a new one
    return record


def write_page() -> Path:
    CACHE.mkdir(parents=True, exist_ok=True)
    lines = ["# The paper's evaluation, regenerated", "",
             "Written by `python bench/paper.py` (do not edit: edit the entries in `bench/paper.py`). Each section "
             "states the revision and date its numbers were computed at, and whether its inputs have changed since.",
             ""]
    for e in ENTRIES.values():
        record = cached(e.name)
        lines += [f"## {e.title}", ""]
        if record is None:
            lines += [f"Not computed yet: `python bench/paper.py --only {e.name}`.", ""]
            continue
        state = status(e)
        note = "" if state == "current" else " **Stale**: its inputs have changed since; rerun it."
        lines += [f"Computed {record['computed_at']} at revision {record['revision']} by `{record['command']}`.{note}", "",
                  e.render(record["result"], CACHE), ""]
    PAGE.write_text("\n".join(lines))
    return PAGE


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--only", action="append", choices=tuple(ENTRIES), help="recompute this entry (repeatable)")
    p.add_argument("--render", action="store_true", help="write the page from the cached results only")
    p.add_argument("--train", action="store_true",
                   help="ship the missing cells of the tables' rows first (python -m learn.ship with PLAN's budgets), "
                        "and train the grids' (Fig. 11, seeds) cells not done yet; without it a grid shows its done cells")
    p.add_argument("--list", action="store_true", help="the entries and their cache state")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    if args.list:
        states = {name: status(e) for name, e in ENTRIES.items()}
        if args.json:
            print(json.dumps(states))
        else:
            for name, state in states.items():
                print(f"{name:<8} {state:<13} {ENTRIES[name].title}")
        return 0
    if not args.render:
        names = args.only or [n for n, e in ENTRIES.items() if status(e) != "current"]
        for name in names:
            run_entry(ENTRIES[name], args.train)
    print(write_page())
    return 0


if __name__ == "__main__":
    sys.exit(main())
