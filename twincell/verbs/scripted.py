"""``twincell scripted``: the geometry planner alone, without the policy, over many episodes.

    twincell scripted --task all --episodes 100 --no-obstacle
    twincell scripted --task pick_place --episodes 50 --obstacle bar --motion 2d --json
"""

from __future__ import annotations

import argparse
import json

from twincell.spec import D_S, TASK_NAMES
from twincell.verbs.options import add_cell_options, add_task_option, positive

HELP = "run the geometry planner alone and report success, collision, overtime"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("scripted", help=HELP)
    add_task_option(p, allow_all=True)
    p.add_argument("--episodes", type=positive, default=100)
    p.add_argument("--step-size", type=float, default=D_S, help=f"D_S, metres per control step (default {D_S})")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_cell_options(p, no_obstacle=True)
    return p


def run(args: argparse.Namespace) -> int:
    from learn.scripted_run import run_scripted_tasks

    tasks = list(TASK_NAMES) if args.task == "all" else [args.task]
    report = run_scripted_tasks(tasks, episodes=args.episodes, seed=args.seed,
                                obstacle=None if args.no_obstacle else args.obstacle, motion=args.motion,
                                step_size=args.step_size, progress=not args.json)
    if args.json:
        print(json.dumps(report))
    else:
        obstacle = "none" if args.no_obstacle else f"{args.obstacle} {args.motion}"
        print(f"geometry planner alone, obstacle: {obstacle}, {args.episodes} episodes per task, seeds {args.seed}..")
        print(f"{'task':<14}{'success':>9}{'collision':>11}{'overtime':>10}{'mean steps':>12}")
        for name, row in report["tasks"].items():
            steps = "-" if row["mean_steps"] is None else f"{row['mean_steps']:.1f}"
            print(f"{name:<14}{row['success_rate']:>9.1%}{row['collision_rate']:>11.1%}{row['overtime_rate']:>10.1%}{steps:>12}")
    return 0
