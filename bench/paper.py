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

Table 2's cells come from the shipped policies' manifests: each is the 200-episode twin evaluation that
``python -m learn.ship`` ran when it shipped the policy (its training command is in the same entry).
"""

from __future__ import annotations

import argparse
import csv
import datetime
import hashlib
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from learn.shipped import METHODS, method_dir  # noqa: E402
from twincell.spec import TASK_NAMES  # noqa: E402

DOCS = ROOT / "docs"
PAGE = DOCS / "paper.md"
CACHE = DOCS / "paper"

TASKS = ("pick_place", "drawer_open", "light_switch", "button_press", "cube_push")  # the paper's column order
assert set(TASKS) == set(TASK_NAMES)
METHOD_NAMES = {"adaptive_ppo": "Adaptive PPO", "ppo": "PPO", "adaptive_sac": "Adaptive SAC", "sac": "SAC",
                "improved_sac": "Improved SAC (Chen et al. [24])", "improved_ppo": "Improved PPO (Luijckers et al. [26])"}
# The paper's Table 2: success rate, standard error, mean completion steps of the successful episodes.
PAPER_TABLE2 = {
    "adaptive_ppo": {"pick_place": (0.945, 0.016, 586.7), "drawer_open": (0.995, 0.005, 298.5),
                     "light_switch": (0.975, 0.011, 323.5), "button_press": (0.98, 0.010, 383.2),
                     "cube_push": (0.985, 0.009, 323.7)},
    "ppo": {"pick_place": (0.66, 0.034, 895.4), "drawer_open": (0.905, 0.021, 387.8),
            "light_switch": (0.745, 0.031, 532.4), "button_press": (0.77, 0.030, 566.5),
            "cube_push": (0.945, 0.016, 390.2)},
    "adaptive_sac": {"pick_place": (0.875, 0.023, 643.5), "drawer_open": (0.96, 0.014, 360.7),
                     "light_switch": (0.945, 0.016, 348.6), "button_press": (0.94, 0.017, 356.5),
                     "cube_push": (0.92, 0.019, 382.8)},
    "sac": {"pick_place": (0.53, 0.035, 950.4), "drawer_open": (0.805, 0.028, 495.2),
            "light_switch": (0.665, 0.033, 618.7), "button_press": (0.705, 0.032, 586.0),
            "cube_push": (0.795, 0.029, 481.9)},
    "improved_sac": {"pick_place": (0.815, 0.028, 683.5), "drawer_open": (0.99, 0.007, 267.3),
                     "light_switch": (0.885, 0.023, 461.8), "button_press": (0.965, 0.013, 498.8),
                     "cube_push": (0.925, 0.019, 319.5)},
    "improved_ppo": {"pick_place": (0.705, 0.032, 672.8), "drawer_open": (0.925, 0.019, 333.5),
                     "light_switch": (0.955, 0.015, 512.2), "button_press": (0.91, 0.020, 343.6),
                     "cube_push": (0.96, 0.014, 299.4)},
}
# The paper's Table 4 (its physical cell, 30 episodes a row): success, overtime, collision, mean time (s).
PAPER_TABLE4 = {
    ("pick_place", "1d"): (27, 3, 0, 11.7), ("pick_place", "2d"): (26, 3, 1, 12.5),
    ("drawer_open", "1d"): (29, 1, 0, 6.0), ("drawer_open", "2d"): (29, 1, 0, 8.1),
    ("light_switch", "1d"): (29, 0, 1, 6.5), ("light_switch", "2d"): (27, 2, 1, 6.9),
    ("button_press", "1d"): (28, 1, 1, 7.7), ("button_press", "2d"): (28, 2, 0, 8.4),
    ("cube_push", "1d"): (30, 0, 0, 6.4), ("cube_push", "2d"): (29, 1, 0, 8.5),
}


@dataclass(frozen=True)
class Entry:
    name: str
    title: str
    inputs: Callable[[], dict]
    compute: Callable[[dict], dict]
    render: Callable[[dict, Path], str]


ENTRIES: dict[str, Entry] = {}


def entry(name: str, title: str, inputs: Callable[[], dict], render: Callable[[dict, Path], str]):
    def register(compute: Callable[[dict], dict]):
        ENTRIES[name] = Entry(name, title, inputs, compute, render)
        return compute
    return register


# -- shared inputs --------------------------------------------------------------------------------------------------
def _sha(path: Path) -> str | None:
    return hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None


def _manifests() -> dict:
    return {m: _sha(method_dir(m) / "manifest.json") for m in METHODS}


def _manifest(method: str) -> dict:
    path = method_dir(method) / "manifest.json"
    return json.loads(path.read_text())["policies"] if path.is_file() else {}


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v:.1%}"


def _relative(path: Path) -> str:
    return path.relative_to(DOCS).as_posix()


# -- Table 2 and Fig. 10: the shipped policies' 200-episode twin evaluations ----------------------------------------
def _table2_inputs() -> dict:
    return {"manifests": _manifests(), "episodes": 200}


def _table2_compute(inputs: dict) -> dict:
    rows = {}
    for method in METHODS:
        cells = {}
        for task, e in _manifest(method).items():
            ev = e["evaluation"]
            cells[task] = {k: ev[k] for k in ("episodes", "success_rate", "success_se", "collision_rate",
                                               "overtime_rate", "mean_steps", "steps_se")}
            cells[task].update(command=e["command"], cell_steps=e["cell_steps"], wall_clock_s=e["wall_clock_s"],
                               sha256=e["sha256"])
        rows[method] = cells
    return {"rows": rows}


def _table2_render(result: dict, out: Path) -> str:
    lines = ["Success ± SE (mean completion steps of the successful episodes), 200 fresh-seed episodes per cell in the "
             "SAPIEN twin, 1D plate; the paper's value below ours. **Bold**: at or above the paper's success.", "",
             "| method | " + " | ".join(TASKS) + " |", "|---|" + "---|" * len(TASKS)]
    misses, absent = [], []
    for method, name in METHOD_NAMES.items():
        cells = result["rows"].get(method, {})
        row, paper = [], []
        for task in TASKS:
            p = PAPER_TABLE2[method][task]
            paper.append(f"paper {p[0]:.1%} ({p[2]:.1f})")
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
        lines.append("| | " + " | ".join(paper) + " |")
    lines += ["", "How each row was made (the manifests in `learn/policies/` and `learn/policies/baselines/METHOD/`):", ""]
    for method, cells in result["rows"].items():
        for task in TASKS:
            if task in cells:
                c = cells[task]
                lines.append(f"- {METHOD_NAMES[method]}, {task}: {c['cell_steps']:,} cell steps, {c['wall_clock_s']:.0f} s "
                             f"of training; `{c['command']}`")
    lines += ["", "Where ours misses the paper's: " + ("; ".join(misses) if misses else "nowhere among the rows trained") + "."]
    if absent:
        lines.append(f"Not trained yet: {', '.join(absent)}.")
    return "\n".join(lines)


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


entry("table2", "Table 2: success and completion steps of the six methods", _table2_inputs, _table2_render)(_table2_compute)
entry("fig10", "Fig. 10: collision and overtime rates per method and task", _table2_inputs, _fig10_render)(_table2_compute)


# -- Fig. 9: learning curves ----------------------------------------------------------------------------------------
CONVERGENCE = ("the first logged step from which the training success rate (last 100 episodes) stays within 5 points "
               "of its final level (the mean of the last tenth of the curve)")


def _curve_files() -> dict[str, Path]:
    files = {}
    for method in METHODS:
        for task in TASKS:
            path = method_dir(method) / f"{task}_learning_curve.csv"
            if path.is_file():
                files[f"{method}/{task}"] = path
    return files


def _fig9_inputs() -> dict:
    return {"curves": {k: _sha(p) for k, p in _curve_files().items()}, "rule": CONVERGENCE}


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


def _fig9_compute(inputs: dict) -> dict:
    curves = {}
    for key, path in _curve_files().items():
        with open(path) as f:
            rows = list(csv.DictReader(f))
        steps = [float(r["cell_steps"]) for r in rows]
        success = [float(r["success_rate"]) for r in rows]
        curves[key] = {"steps": steps, "success": success, "return": [float(r["mean_return"]) for r in rows],
                       "converged_at": convergence_step(steps, success), "final": success[-1] if success else None}
    return {"curves": curves}


def _fig9_render(result: dict, out: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = result["curves"]
    if not curves:
        return "No learning curve is shipped yet (they ship beside the baselines' policies)."
    fig, axes = plt.subplots(1, len(TASKS), figsize=(16, 3.4), sharey=True)
    for ax, task in zip(axes, TASKS):
        for key, c in sorted(curves.items()):
            method, t = key.split("/")
            if t != task:
                continue
            line, = ax.plot([s / 1e6 for s in c["steps"]], c["success"], label=METHOD_NAMES[method].split(" (")[0])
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
        for handle, label in zip(*ax.get_legend_handles_labels()):
            labels.setdefault(label, handle)
    fig.legend(list(labels.values()), list(labels), loc="lower right", fontsize=7)
    fig.tight_layout()
    png = out / "fig9.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    lines = [f"![Fig. 9]({_relative(png)})", "", f"Convergence step (the dots): {CONVERGENCE}.", "",
             "| method | task | budget (cell steps) | converged at | final training success |", "|---|---|---|---|---|"]
    for key, c in sorted(curves.items()):
        method, task = key.split("/")
        lines.append(f"| {METHOD_NAMES[method]} | {task} | {c['steps'][-1]:,.0f} | {c['converged_at']:,.0f} | "
                     f"{_pct(c['final'])} |")
    return "\n".join(lines)


entry("fig9", "Fig. 9: learning curves with the convergence step", _fig9_inputs, _fig9_render)(_fig9_compute)


# -- Table 4: closed loop with perception in the loop ---------------------------------------------------------------
def _table4_inputs() -> dict:
    return {"manifest": _manifests()["adaptive_ppo"], "episodes": 30, "motions": ["1d", "2d"], "seed": 0,
            "command": "python bench/bench_closed_loop.py --episodes 30 --motions 1d 2d"}


def _table4_compute(inputs: dict) -> dict:
    import tempfile

    sys.path.insert(0, str(ROOT / "bench"))
    from bench_closed_loop import run as closed_loop

    with tempfile.TemporaryDirectory(prefix="paper_table4_") as folder:
        rows = closed_loop(TASKS, inputs["motions"], inputs["episodes"], inputs["seed"], False, Path(folder),
                           progress=lambda row: print(f"  {row['task']} {row['motion']}: {row['success']}/{row['episodes']}",
                                                      file=sys.stderr))
    return {"rows": [{k: r[k] for k in ("task", "motion", "episodes", "success", "overtime", "collision", "mean_time_s",
                                        "lost")} for r in rows]}


def _table4_render(result: dict, out: Path) -> str:
    lines = ["Live sessions on the Zenoh bus, lockstep, perception of 640×480 noisy frames in the loop, the shipped 1D "
             "policies with the task zone; 30 episodes a row. The paper's is its physical cell.", "",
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
    return "\n".join(lines)


entry("table4", "Table 4: the closed loop with perception, 1D and 2D", _table4_inputs, _table4_render)(_table4_compute)


# -- Fig. 8: the BO study ---------------------------------------------------------------------------------------------
FIG8 = ("tuning_params.png", "tuning_metrics.png", "tuning_objective.png")


def _fig8_inputs() -> dict:
    return {"files": {name: _sha(DOCS / name) for name in (*FIG8, "tuning.md")}}


def _fig8_compute(inputs: dict) -> dict:
    missing = [n for n, sha in inputs["files"].items() if sha is None]
    if missing:
        raise SystemExit(f"paper: fig8 needs {missing} in docs/ (written by `twincell tune ... --report docs`)")
    return {"plots": list(FIG8)}


def _fig8_render(result: dict, out: Path) -> str:
    return "\n".join(["The training-based BO study of `docs/tuning.md` (its command, trials and budget are there), as it "
                      "stands; `twincell tune --show STUDY --report docs` redraws it from its journal.", ""] +
                     [f"![{name}]({name})" for name in result["plots"]])


entry("fig8", "Fig. 8: the BO study of D_T, D_F and D_S", _fig8_inputs, _fig8_render)(_fig8_compute)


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


def run_entry(e: Entry) -> dict:
    inputs = e.inputs()
    print(f"paper: computing {e.name} ...", file=sys.stderr)
    record = {"name": e.name, "inputs": inputs, "inputs_hash": _hash(inputs), "revision": _revision(),
              "computed_at": datetime.date.today().isoformat(), "command": f"python bench/paper.py --only {e.name}",
              "result": e.compute(inputs)}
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
             "", "Not here yet (issue 21): the Improved SAC and Improved PPO rows, Table 3 and Fig. 13 (the large plate, "
             "the bar, 2D and 3D), Fig. 11 (the reward factor α), adaptive PPO over 5 training seeds.", ""]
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
            run_entry(ENTRIES[name])
    print(write_page())
    return 0


if __name__ == "__main__":
    sys.exit(main())
