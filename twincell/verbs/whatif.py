"""``twincell whatif``: re-run each logged episode's world with other planner parameters.

    twincell whatif datasets/collision.mcap --set D_T=0.29
    twincell whatif real.mcap --set D_T=0.2                       # a real cell's log: its logged world
    twincell whatif datasets/collision.mcap --world logged        # the obstacle's logged path, not the seed's
    twincell whatif runs/ --where task=pick_place --set D_T=0.2   # every log of a folder (a catalog query)
    twincell whatif runs/ --set D_T=0.2 --ray 10.0.0.5:6379 --json

Over a folder it prints each log's table and a summary line; it exits 1 when an episode's world could not be
rebuilt or a log could not be re-run, else 0.
"""

from __future__ import annotations

import argparse
import json
import sys
from functools import partial
from pathlib import Path

from replay.changes import parse_changes
from replay.whatif import WORLDS, whatif
from twincell.errors import ConfigError
from twincell.verbs.options import log_or_folder, positive

HELP = "re-run each logged episode's world with other planner parameters"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("whatif", help=HELP)
    p.add_argument("log", type=log_or_folder, help="a log, or a folder of logs (its .mcap files)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="D_T=0.2, D_S=0.03, task_zone=0, mode=pure|adaptive|geometry (repeatable)")
    p.add_argument("--policy", help="another policy file")
    p.add_argument("--world", choices=WORLDS, default=None,
                   help="seed: rebuild each episode from its seed (the default where the log has seeds); logged: "
                        "from the log itself, the obstacle on its logged path and the parts at their logged starts "
                        "(the only world of a real cell's log)")
    p.add_argument("--where", action="append", default=[], metavar="FIELD=VALUE",
                   help="a folder: only its logs with an episode that matches, as `datasets list --where` (repeatable)")
    p.add_argument("--jobs", type=positive, default=None, help="a folder: logs re-run at once (default: the CPUs)")
    p.add_argument("--ray", metavar="ADDRESS", default=None, help="a folder: re-run its logs on the Ray cluster")
    p.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    changes = parse_changes(args.set)
    if args.policy:
        changes["policy"] = args.policy
    if Path(args.log).is_dir():
        return _run_folder(args, changes)
    for flag, value in (("--where", args.where), ("--jobs", args.jobs), ("--ray", args.ray)):
        if value:
            raise ConfigError(f"{flag} is for a folder of logs; {args.log} is one log")
    report = whatif(args.log, changes, progress=not args.json, world=args.world)
    for warning in report.pop("warnings"):
        print(f"twincell whatif: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(report))
        return 1 if report["not_rebuilt"] else 0
    return _print_table(args.log, report, changes)


def _one_log(path: str, changes: dict, world: str | None) -> dict:
    return whatif(path, changes, world=world)


def _run_folder(args: argparse.Namespace, changes: dict) -> int:
    from replay.fleet import run_over_logs, select_logs

    paths = select_logs(args.log, args.where)
    if not paths:
        raise ConfigError(f"{args.log}: no log{' matches ' + ' '.join(args.where) if args.where else ''}")
    results = run_over_logs(paths, partial(_one_log, changes=changes, world=args.world), jobs=args.jobs,
                            ray_address=args.ray, progress=not args.json, desc="whatif")
    failed = [r for r in results if not r.ok]
    reports = [r.value for r in results if r.ok]
    episodes = sum(len(r["episodes"]) for r in reports)
    changed = sum(r["changed"] for r in reports)
    not_rebuilt = sum(r["not_rebuilt"] for r in reports)
    summary = {"logs": len(results), "failed": len(failed), "episodes": episodes, "changed": changed,
               "not_rebuilt": not_rebuilt}
    if args.json:
        print(json.dumps({"reports": reports, "errors": [{"log": r.path, "error": r.error} for r in failed],
                          "summary": summary}))
    else:
        for report in reports:
            for warning in report.pop("warnings"):
                print(f"twincell whatif: {warning}", file=sys.stderr)
            _print_table(report["log"], report, changes)
            print()
        for r in failed:
            print(f"{r.path}: not re-run: {r.error}")
        print(f"{len(results)} logs, {episodes} episodes: {changed} outcomes changed"
              + (f", {not_rebuilt} episode(s) not rebuilt" if not_rebuilt else "")
              + (f", {len(failed)} log(s) failed" if failed else ""))
    return 1 if failed or not_rebuilt else 0


def _print_table(log: str, report: dict, changes: dict) -> int:
    was = ", ".join(f"{k}={v}" for k, v in sorted(report["logged_planner"].items()) if k != "reward") or "defaults"
    now = ", ".join(f"{k}={v}" for k, v in sorted(changes.items())) or "no change"
    print(f"{log}: logged with {was}; what if {now} (the {report['world']} world)")
    print(f"{'episode':>7}{'seed':>12}   {'logged':<22}{'what if':<18}{'min D_ro':>9}{'RL steps':>9}")
    for r in report["episodes"]:
        lg, wi = r["logged"], r["whatif"]
        seed = "-" if r["seed"] is None else r["seed"]
        if wi is None:
            print(f"{r['episode']:>7}{seed:>12}   {lg['outcome'] + ' @' + str(lg['steps']):<22}not re-run: {r['error']}")
            continue
        past = r.get("world", {}).get("past_log_s", 0.0)
        print(f"{r['episode']:>7}{seed:>12}   {lg['outcome'] + ' @' + str(lg['steps']):<22}"
              f"{wi['outcome'] + ' @' + str(wi['steps']):<18}{wi['min_d_ro']:>9.3f}{wi['rl_steps']:>9}"
              + (f"   (the obstacle ran {past:.1f} s past the log along its rail)" if past else ""))
    done = len(report["episodes"]) - report["not_rebuilt"]
    print(f"{report['changed']} of {done} outcomes changed"
          + (f"; {report['not_rebuilt']} episode(s) could not be rebuilt" if report["not_rebuilt"] else ""))
    if report["world"] == "logged" and report["episodes"]:
        first = next((r["world"] for r in report["episodes"] if r.get("world")), None)
        if first:
            print(f"the obstacle's path: {first['obstacle_method']}")
    return 1 if report["not_rebuilt"] else 0
