"""Closed-loop results with perception in the loop, as the paper's Table 4: live sessions (every node
its own process on the Zenoh bus, the twin fed by perception of 640×480 noisy frames), N episodes per
task and motion; success, overtime, collision and the mean completion time of the successful episodes.

    python bench/bench_closed_loop.py --episodes 30 --motions 1d 2d            # the paper's protocol
    python bench/bench_closed_loop.py --episodes 5 --tasks pick_place --json

Logs are recorded without the camera images (``--skip-images``) to keep them small; ``--ground-truth``
feeds the twin from the plant instead, to separate perception error from planning error.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from capture.session import SessionConfig, run_session  # noqa: E402
from twincell.paper import TABLE4  # noqa: E402
from twincell.spec import CellSpec  # noqa: E402

TASKS = ("pick_place", "drawer_open", "light_switch", "button_press", "cube_push")
PAPER_TABLE4 = {cell: row[0] for cell, row in TABLE4.items()}  # (task, motion) -> the paper's success out of 30


def run(tasks, motions, episodes, seed, ground_truth, out_dir: Path, progress) -> list[dict]:
    rows = []
    for task in tasks:
        for motion in motions:
            t0 = time.time()
            summary = run_session(SessionConfig(spec=CellSpec(task=task, motion=motion), episodes=episodes, seed=seed, record=str(out_dir / f"{task}_{motion}.mcap"), record_images=False, ground_truth=ground_truth), progress=lambda _: None)
            eps = summary["episodes"]
            ok = [e for e in eps if e["outcome"] == "success"]
            row = {"task": task, "motion": motion, "episodes": len(eps),
                   "success": len(ok), "overtime": sum(e["outcome"] == "overtime" for e in eps),
                   "collision": sum(e["outcome"] == "collision" for e in eps),
                   "aborted": sum(e["outcome"] == "aborted" for e in eps),
                   "mean_time_s": round(sum(e["seconds"] for e in ok) / len(ok), 2) if ok else None,
                   "wall_s": round(time.time() - t0, 1), "lost": (summary["recorder"] or {}).get("lost"),
                   "failure": summary["failure"], "log": summary["log"]}
            rows.append(row)
            with open(out_dir / "table4.jsonl", "a") as f:  # partial results survive an interrupted run
                f.write(json.dumps(row) + "\n")
            progress(row)
    return rows


def markdown(rows: list[dict], episodes: int, ground_truth: bool) -> str:
    feed = "the plant's true poses" if ground_truth else "perception of 640×480 noisy frames"
    lines = [f"Closed loop, twin fed by {feed}; {episodes} episodes per task and motion.", "",
             "| task | motion | success | overtime | collision | mean time (s) | paper success |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        paper = PAPER_TABLE4.get((r["task"], r["motion"]))
        lines.append(f"| {r['task']} | {r['motion']} | {r['success']}/{r['episodes']} | {r['overtime']}/{r['episodes']} | "
                     f"{r['collision']}/{r['episodes']} | {r['mean_time_s'] if r['mean_time_s'] is not None else '-'} | "
                     f"{f'{paper}/30' if paper else '-'} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--motions", nargs="+", default=["1d", "2d"], choices=("1d", "2d", "3d"))
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ground-truth", action="store_true")
    parser.add_argument("--out", help="folder for the logs and results (default: a temporary one)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="twincell-table4-"))
    out.mkdir(parents=True, exist_ok=True)
    rows = run(args.tasks, args.motions, args.episodes, args.seed, args.ground_truth, out,
               (lambda _: None) if args.json else (lambda r: print(json.dumps(r), flush=True)))
    (out / "table4.json").write_text(json.dumps(rows, indent=1))
    table = markdown(rows, args.episodes, args.ground_truth)
    (out / "table4.md").write_text(table + "\n")
    print(json.dumps(rows) if args.json else table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
