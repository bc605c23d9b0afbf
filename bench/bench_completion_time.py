"""Where an episode's time goes (issue 21, completion time): the planner's decisions of session logs counted by stage
and mode, and the policy's steps by D_ro band, so that the time the policy spends hovering beside a plate it need
not avoid yet shows apart from the manipulation and the geometry planner's travel.

Usage: ``python bench/bench_completion_time.py LOG [LOG ...] [--task T] [--json]`` with the project root importable.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from replay.logged import LoggedSession  # noqa: E402

MODES = {1: "geometry", 2: "policy", 3: "halt"}
STAGES = {1: "approaching", 2: "manipulating", 3: "executing"}
BANDS = ((0.0, 0.18, "D_ro < D_F (0.18)"), (0.18, 0.25, "0.18 ≤ D_ro < 0.25"), (0.25, 10.0, "0.25 ≤ D_ro ≤ D_T"))


def where_time(paths: list[str], task: str | None = None) -> dict:
    by_stage: collections.Counter = collections.Counter()
    bands: collections.Counter = collections.Counter()
    episodes, steps, zone = set(), 0, 0
    for path in paths:
        log = LoggedSession(path, images=False)
        if task and log.settings.task != task:
            continue
        for logged in log.ordered("planner/decision"):
            d = logged.message
            episodes.add((path, d.header.episode))
            mode = MODES.get(d.mode, "unknown")
            by_stage[(STAGES.get(d.stage, str(d.stage)), mode)] += 1
            steps += 1
            zone += bool(d.task_zone)
            if mode == "policy":
                bands[next(name for low, high, name in BANDS if low <= d.d_ro < high)] += 1
    if not steps:
        raise SystemExit(f"bench_completion_time: no planner decisions in {paths}" + (f" for task {task}" if task else ""))
    return {"episodes": len(episodes), "steps": steps, "steps_per_episode": round(steps / len(episodes), 1),
            "seconds_per_episode": round(steps / len(episodes) / 20, 2), "task_zone_steps": zone,
            "by_stage_and_mode": {f"{s} / {m}": n for (s, m), n in sorted(by_stage.items())},
            "policy_steps_by_d_ro": {name: bands[name] for _, _, name in BANDS}}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("logs", nargs="+")
    p.add_argument("--task")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    report = where_time(args.logs, args.task)
    if args.json:
        print(json.dumps(report))
        return 0
    n = report["steps"]
    print(f"{report['episodes']} episodes, {report['steps_per_episode']} steps ({report['seconds_per_episode']} s of "
          f"cell time) an episode; {report['task_zone_steps']} steps in the task zone")
    for key, count in report["by_stage_and_mode"].items():
        print(f"  {key:<26}{count:>7}  {count / n:6.1%}")
    policy = sum(report["policy_steps_by_d_ro"].values())
    print(f"  the policy's {policy} steps by D_ro:")
    for name, count in report["policy_steps_by_d_ro"].items():
        print(f"    {name:<22}{count:>7}  {count / max(policy, 1):6.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
