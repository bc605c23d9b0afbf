"""The learning report: a Table 2-style markdown of the shipped policies' evaluations (and any other
evaluated runs), with the learning curves of Fig. 9 as a PNG.

    python -m learn.report --runs runs -o docs/learning.md
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

from learn.shipped import read_manifest
from learn.train import plot_learning_curves
from twincell.paper import TABLE2

# The paper's Table 2 (adaptive PPO row), success rates, for comparison.
PAPER_ADAPTIVE_PPO = {task: cell[0] for task, cell in TABLE2["adaptive_ppo"].items()}


def _row(task: str, ev: dict, extra: str = "") -> str:
    steps = "–" if ev.get("mean_steps") is None else f"{ev['mean_steps']:.0f} ± {ev.get('steps_se') or 0:.0f}"
    paper = PAPER_ADAPTIVE_PPO.get(task)
    return (f"| {task} | {ev['success_rate']:.1%} ± {ev['success_se']:.1%} | {steps} | {ev['collision_rate']:.1%} "
            f"| {ev['overtime_rate']:.1%} | {paper:.1%} | {extra} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", default="runs")
    parser.add_argument("-o", "--output", default="docs/learning.md")
    args = parser.parse_args()
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    manifest = read_manifest()["policies"]
    lines = ["# Learning results", "",
             "Adaptive PPO (geometry while D_ro > D_T, the policy otherwise), D_T = 0.29 m, D_F = 0.18 m, D_S = 0.037,",
             "1D plate obstacle, trained on that switch; evaluated in the SAPIEN twin over fresh seeds with the task",
             "zone (within 0.15 m of the grasp or the goal the switch distance is D_F, more for a plate closing in;",
             "`planning/adaptive.py`) and the paper's metrics: success ± SE, mean completion steps of the",
             "successful episodes ± SE, collision and overtime rates.", "",
             "| task | success | mean steps | collision | overtime | paper (Table 2) | training |",
             "|---|---|---|---|---|---|---|"]
    curves = {}
    for task, entry in manifest.items():
        ev = entry["evaluation"]
        lines.append(_row(task, ev, f"{entry['cell_steps']:,} cell steps, {entry['wall_clock_s']:.0f} s"))
        for stage in ("kinematic", ""):
            path = Path(args.runs) / (f"{task}_{stage}" if stage else task) / "learning_curve.csv"
            if path.is_file():
                with open(path) as f:
                    curves[f"{task} ({stage or 'twin'})"] = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    lines += ["", "Reproduce a row: the `command` of its entry in `learn/policies/manifest.json`.", ""]
    pure = sorted(Path(args.runs).glob("*_pure/train.json"))
    if pure:
        lines += ["## Pure PPO (the policy acts on every step)", "",
                  "| task | training success, last 100 episodes (kinematic cell) | twin evaluation | training |",
                  "|---|---|---|---|"]
        for path in pure:
            summary = json.loads(path.read_text())
            with open(path.parent / "learning_curve.csv") as f:
                rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
            curves[f"{summary['task']} (pure)"] = rows
            ev_path = path.parent / "eval.json"
            ev = json.loads(ev_path.read_text()) if ev_path.is_file() else None
            twin = (f"{ev['success_rate']:.1%} success, {ev['collision_rate']:.1%} collision, {ev['overtime_rate']:.1%} "
                    f"overtime ({ev['episodes']} episodes)") if ev else "not run"
            lines.append(f"| {summary['task']} | {rows[-1]['success_rate']:.1%} | {twin} | "
                         f"{summary['cell_steps']:,} cell steps, {summary['wall_clock_s']:.0f} s |")
        lines += ["", "Reproduce: `twincell train --task T --mode pure --steps 300000 -o runs/T_pure`, then "
                  "`twincell eval --task T --mode pure --policy runs/T_pure/policy.policy --episodes 50`.", ""]
    if curves:
        png = out.with_name("learning_curves.png")
        plot_learning_curves(curves, png)
        lines += [f"![learning curves]({png.name})", "",
                  "Training success rate over the last 100 episodes in which the policy acted, against cell steps."]
    out.write_text("\n".join(lines) + "\n")
    print(out)


if __name__ == "__main__":
    main()
