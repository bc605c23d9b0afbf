"""``twincell whatif``: re-run each logged episode's world with other planner parameters.

    twincell whatif datasets/collision.mcap --set D_T=0.29
"""

from __future__ import annotations

import argparse
import json
import sys

from replay.changes import parse_changes
from replay.whatif import whatif
from twincell.verbs.options import log_file

HELP = "re-run each logged episode's world with other planner parameters"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("whatif", help=HELP)
    p.add_argument("log", type=log_file)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="D_T=0.2, D_S=0.03, task_zone=0, mode=pure|adaptive|geometry (repeatable)")
    p.add_argument("--policy", help="another policy file")
    p.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    changes = parse_changes(args.set)
    if args.policy:
        changes["policy"] = args.policy
    report = whatif(args.log, changes, progress=not args.json)
    for warning in report.pop("warnings"):
        print(f"twincell whatif: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(report))
        return 0
    was = ", ".join(f"{k}={v}" for k, v in sorted(report["logged_planner"].items()) if k != "reward") or "defaults"
    now = ", ".join(f"{k}={v}" for k, v in sorted(changes.items())) or "no change"
    print(f"{args.log}: logged with {was}; what if {now}")
    print(f"{'episode':>7}{'seed':>12}   {'logged':<18}{'what if':<18}{'min D_ro':>9}{'RL steps':>9}")
    for r in report["episodes"]:
        lg, wi = r["logged"], r["whatif"]
        print(f"{r['episode']:>7}{r['seed']:>12}   {lg['outcome'] + ' @' + str(lg['steps']):<18}"
              f"{wi['outcome'] + ' @' + str(wi['steps']):<18}{wi['min_d_ro']:>9.3f}{wi['rl_steps']:>9}")
    print(f"{report['changed']} of {len(report['episodes'])} outcomes changed")
    return 0
