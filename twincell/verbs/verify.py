"""``twincell verify``: re-run a log's cores on their logged inputs and compare every output byte for byte.

    twincell verify datasets/pick_place.mcap --json
    twincell verify run.mcap --cores planner --set D_T=0.2      # a divergence is expected
"""

from __future__ import annotations

import argparse
import json
import sys

from replay.changes import parse_changes
from replay.verify import EXIT_CODES, VerifyReport, verify
from twincell.verbs.options import log_file

HELP = "re-run the cores on a log's inputs and compare every output byte for byte"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("verify", help=HELP)
    p.add_argument("log", type=log_file)
    p.add_argument("--cores", default="perception,twin,planner,plant",
                   help="which cores to re-run, comma-separated (default: all; perception needs the images)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="re-run with a changed planner parameter (D_T, D_S, task_zone) or policy: a divergence is "
                        "expected")
    p.add_argument("--workers", type=int, default=None,
                   help="processes to re-run the cores in, one core each (default: the CPUs; 1: all in this process, "
                        "as under an emulator)")
    p.add_argument("--tolerance", action="store_true",
                   help="for a machine that cannot give the same bits (another architecture): a message whose every "
                        "differing field is within replay/tolerance.py's table is equivalent. Exit 0 identical, "
                        "3 equivalent, 1 diverged")
    p.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    cores = tuple(c.strip() for c in args.cores.split(",") if c.strip())
    report = verify(args.log, cores, parse_changes(args.set), progress=not args.json, workers=args.workers,
                    tolerant=args.tolerance)
    for warning in report.warnings:
        print(f"twincell verify: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(_summary(report))
    return EXIT_CODES.get(report.verdict, 1)


def _summary(report: VerifyReport) -> str:
    lines = []
    for name, c in report.cores.items():
        state = (f"skipped: {c.skipped}" if c.skipped else f"{c.divergent} differ" if c.divergent
                 else f"{c.equivalent} within tolerance" if c.equivalent else "identical")
        lines.append(f"  {name:<11}{c.checked:>7} messages  {state}")
    speed = f", {report.log_seconds / report.seconds:.1f}× real time" if report.seconds > 0 and report.log_seconds else ""
    first = report.first_divergence
    equivalent = sum(c.equivalent for c in report.cores.values())
    largest = ", ".join(f"{k} {v:.2g}" for k, v in sorted(report.max_delta.items(), key=lambda kv: -kv[1])[:4])
    head = (f"identical: {report.messages_checked} messages re-run in {report.seconds:.1f} s{speed}" if report.identical
            else f"DIVERGED at {first}" if first
            else f"equivalent within tolerance: {equivalent} of {report.messages_checked} messages differ in their "
                 f"last bits (largest Δ: {largest})" if report.verdict == "equivalent"
            else "damaged: what could be read is identical, the rest was not verified" if report.damaged
            else "nothing to verify: the log holds no core outputs")
    return "\n".join([f"{report.log}: {head}", *lines])
