"""``twincell view``: a log as a rerun recording, laid out for the cell.

    twincell view run.mcap -o run.rrd && rerun run.rrd
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from replay.view import convert, open_viewer
from twincell.verbs.options import log_file

HELP = "a rerun recording of a log, laid out for the cell"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("view", help=HELP)
    p.add_argument("log", type=log_file)
    p.add_argument("-o", "--output", help="the .rrd file to write")
    p.add_argument("--spawn", action="store_true", help="also open it in the rerun viewer")
    p.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    report = convert(args.log, args.output, progress=not args.json)
    if report.damage:
        d = report.damage[0]
        more = f" (and {len(report.damage) - 1} more damaged place(s))" if len(report.damage) > 1 else ""
        print(f"twincell view: {args.log}: damaged at byte {d.offset}: {d.reason}{more}; the recording has the "
              f"{report.messages} messages that could be read (`twincell recover {args.log} -o fixed.mcap` repairs the log)",
              file=sys.stderr)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(f"{report.output}: {report.messages} messages, {len(report.entities)} entities, "
              f"{Path(report.output).stat().st_size / 1e6:.1f} MB in {report.seconds:.1f} s; open it with `rerun {report.output}`")
    if getattr(args, "spawn", False):
        problem = open_viewer(report.output)
        if problem is not None:
            print(f"twincell view: could not open the viewer: {problem}; the recording is at {report.output}",
                  file=sys.stderr)
            return 1
    return 0
