"""``twincell info``: what a log holds: channels, counts, duration, metadata, the machine, episodes.

    twincell info datasets/pick_place.mcap --json
    twincell info run.mcap --scan          # read every record and check every chunk's CRC

An intact log is read through its MCAP summary and indexes; one without a usable summary (a killed
recorder's) is read record by record, and says where it is damaged (``replay/info.py``).
"""

from __future__ import annotations

import argparse
import json

from twincell.verbs.options import log_file

HELP = "what a log holds: channels, counts, duration, metadata, episodes"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help=HELP)
    p.add_argument("log", type=log_file)
    p.add_argument("--scan", action="store_true",
                   help="read every record and check every chunk, not only the summary, its indexes and the chunks "
                        "that hold the episode events (the same answer for an intact log; finds damage in any chunk)")
    p.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    from replay.info import log_info

    info = log_info(args.log, progress=not args.json, scan=args.scan)
    if args.json:
        print(json.dumps(info))
        return 0
    session = info["metadata"].get("session", {})
    print(f"{info['file']}: {info['bytes'] / 1e6:.1f} MB, format {info['format_version'] or 'not a twincell log'}, "
          f"{info['messages']} messages over {info['duration_s']:.1f} s; {info['lost']} lost, {info['malformed']} malformed")
    if session:
        print(f"session: task {session.get('task')}, obstacle {session.get('obstacle')} {session.get('motion')}, "
              f"twin fed by {session.get('source')}, clock {session.get('clock')}; "
              f"source {info['metadata'].get('source', {}).get('revision', '?')}")
    machine = info["metadata"].get("machine")
    print(f"machine: {machine.get('cpu_model', '?')} ({machine.get('machine', '?')}), numerics profile "
          f"{machine.get('numerics_profile', 'none')}" + (f" (differs: {machine['numerics_differs']})"
                                                          if machine.get("numerics_differs") else "")
          if machine else "machine: not recorded (a log from before the numerics profile)")
    print(f"\n{'topic':<44}{'schema':<34}{'messages':>9}{'MB':>9}")
    for topic, c in info["channels"].items():
        print(f"{topic:<44}{(c['schema'] or c['encoding']):<34}{c['messages']:>9}{c['bytes'] / 1e6:>9.1f}")
    if info["episodes"]:
        print(f"\n{'episode':>7}  {'task':<13}{'seed':>12}  {'outcome':<10}{'steps':>6}{'seconds':>9}")
        for e in info["episodes"]:
            print(f"{e['episode']:>7}  {e.get('task', '?'):<13}{e.get('seed', 0):>12}  {e.get('outcome', 'running'):<10}"
                  f"{e.get('steps', 0):>6}{e.get('seconds', 0):>9.2f}")
    for d in info["damage"]:
        print(f"damaged at byte {d['offset']}: {d['reason']} (twincell recover {info['file']} -o fixed.mcap)")
    return 0

