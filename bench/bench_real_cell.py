"""The real-cell path against the emulated controller: success over N episodes per task (Table 4's rows).

    python bench/bench_real_cell.py --episodes 30 --tasks all            # the issue's table (hours of wall clock)
    python bench/bench_real_cell.py --episodes 3 --tasks drawer_open --json

Each task runs ``twincell jaka-sim`` (its world seeded by --seed, a new seed each episode) and
``twincell session --robot jaka:… --camera bus`` against it, recorded. A safety outcome ends a session on
purpose (nothing is cleared by software), so the bench starts a fresh controller and session for the
episodes that remain, with the next seeds. It prints one row per task: success, collision (the
controller's protective stop), overtime, other outcomes, and the mean time of the successful episodes;
beside the paper's Table 4 (the physical cell, 30 episodes, 1D). Wall clock: the episodes run in real time.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

from capture.bus import free_port
from twincell.paper import TABLE4
from twincell.spec import TASK_NAMES

PAPER_TABLE4_1D = {task: row for (task, motion), row in TABLE4.items() if motion == "1d"}  # success, overtime, collision, s


def _twincell(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "twincell.cli", *args], text=True, **kw)


def run_task(task: str, episodes: int, seed: int, folder: Path) -> list[dict]:
    """``episodes`` episodes of ``task`` against fresh emulated controllers; their rows as the sessions said."""
    rows: list[dict] = []
    while len(rows) < episodes:
        camera = f"tcp/127.0.0.1:{free_port()}"
        err = open(folder / f"{task}-{len(rows)}.jaka-sim.err", "w")
        sim = _twincell("jaka-sim", "--task", task, "--seed", str(seed + len(rows)), "--port", "0", "--state-port",
                        "0", "--listen", camera, "--json", stdout=subprocess.PIPE, stderr=err)
        try:
            where = json.loads(sim.stdout.readline())
            robot = f"jaka:127.0.0.1:{where['command_port']}:{where['state_port']}"
            log = folder / f"{task}-{len(rows)}.mcap"
            session = _twincell("session", "--robot", robot, "--camera", "bus", "--camera-endpoint", camera,
                                "--task", task, "--episodes", str(episodes - len(rows)), "--record", str(log),
                                "--skip-images", "--json", stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
            out, _ = session.communicate()
        finally:
            sim.send_signal(signal.SIGINT)
            try:
                sim.wait(timeout=30)
            except subprocess.TimeoutExpired:
                sim.kill()
            err.close()
        summary = json.loads(out.strip().splitlines()[-1])
        done = summary["episodes"]
        if not done:
            raise RuntimeError(f"{task}: a session ran no episode ({summary.get('failure')}); logs in {folder}")
        lost = (summary.get("recorder") or {}).get("lost", 0)
        rows += [{**e, "lost": lost, "log": str(log)} for e in done]
    return rows[:episodes]


def table(results: dict[str, list[dict]]) -> str:
    lines = ["| task | episodes | success | collision (protective stop) | overtime | other | mean time (s) | "
             "paper (Table 4, 1D): success, overtime, collision, time |", "|---|---|---|---|---|---|---|---|"]
    for task, rows in results.items():
        n, c = len(rows), Counter(r["outcome"] for r in rows)
        other = ", ".join(f"{k} {v}" for k, v in sorted(c.items()) if k not in ("success", "protective_stop", "overtime"))
        times = [r["seconds"] for r in rows if r["outcome"] == "success"]
        mean = f"{sum(times) / len(times):.1f}" if times else "-"
        p = PAPER_TABLE4_1D[task]
        lines.append(f"| {task} | {n} | {c['success']}/{n} | {c['protective_stop']}/{n} | {c['overtime']}/{n} | "
                     f"{other or '-'} | {mean} | {p[0]}/30, {p[1]}/30, {p[2]}/30, {p[3]} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["all"], choices=(*TASK_NAMES, "all"))
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1000, help="the emulator's world seed of each task's first episode")
    parser.add_argument("--out", default=None, help="folder for the logs (default: a temporary folder)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    tasks = list(TASK_NAMES) if args.tasks == ["all"] else args.tasks
    folder = Path(args.out or tempfile.mkdtemp(prefix="bench-real-cell-"))
    folder.mkdir(parents=True, exist_ok=True)
    results = {}
    for task in tasks:
        results[task] = run_task(task, args.episodes, args.seed, folder)
        if not args.json:
            print(table({task: results[task]}).splitlines()[-1], flush=True)
    if args.json:
        print(json.dumps({"logs": str(folder), "tasks": results}))
    else:
        print(f"\n{table(results)}\n\nlogs: {folder}; lost messages: "
              f"{sum(r['lost'] for rows in results.values() for r in rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
