"""The replay verbs of ``twincell``: info, play, verify, whatif, explain, view and datasets.

Each verb's work lives in its own module (``replay/<verb>.py``); this file only declares the arguments
and imports the module when the verb runs, so that ``twincell --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["add_replay_parsers"]


def _log_file(value: str) -> str:
    if not Path(value).is_file():
        raise argparse.ArgumentTypeError(f"{value}: no such log file")
    return value


def _positive_float(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not x > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value!r}")
    return x


def add_replay_parsers(sub) -> None:
    p = sub.add_parser("info", help="what a log holds: channels, counts, duration, metadata, episodes")
    p.add_argument("log", type=_log_file)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("play", help="publish a log back onto the bus with its original timing")
    p.add_argument("log", type=_log_file)
    p.add_argument("--rate", type=_positive_float, default=1.0, help="speed factor (default 1: real time)")
    p.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    p.add_argument("--topics", nargs="+", metavar="PATTERN",
                   help="only topics matching these globs (on the key or its suffix, e.g. 'camera/*')")
    p.add_argument("--start", type=float, default=0.0, metavar="SECONDS", help="skip this much of the log")
    p.add_argument("--paused", action="store_true", help="wait for Enter before the first message")
    p.add_argument("--cell", help="publish under twincell/<cell>/ instead of the log's own cell")
    p.add_argument("--port", type=int, default=0, help="listen on this loopback port (0: only connect)")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_run("replay.play", "cmd_play"))

    p = sub.add_parser("verify", help="re-run the cores on a log's inputs and compare every output byte for byte")
    p.add_argument("log", type=_log_file)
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
    p.set_defaults(func=_run("replay.verify", "cmd_verify"))

    p = sub.add_parser("whatif", help="re-run each logged episode's world with other planner parameters")
    p.add_argument("log", type=_log_file)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="D_T=0.2, D_S=0.03, task_zone=0, mode=pure|adaptive|geometry (repeatable)")
    p.add_argument("--policy", help="another policy file")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run("replay.whatif", "cmd_whatif"))

    p = sub.add_parser("explain", help="the planner's decision at a time and the chain of messages behind it")
    p.add_argument("log", type=_log_file)
    p.add_argument("--at", type=float, required=True, metavar="SECONDS",
                   help="cell time from the log's start (the decision in force then)")
    p.add_argument("--episode", type=int, help="count --at from this episode's start instead")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run("replay.explain", "cmd_explain"))

    p = sub.add_parser("view", help="a rerun recording of a log, laid out for the cell")
    p.add_argument("log", type=_log_file)
    p.add_argument("-o", "--output", help="the .rrd file to write")
    p.add_argument("--spawn", action="store_true", help="also open it in the rerun viewer")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_run("replay.view", "cmd_view"))

    p = sub.add_parser("datasets", help="a catalog over a folder of logs; the golden episodes")
    dsub = p.add_subparsers(dest="action", required=True)
    d = dsub.add_parser("list", help="one line per log: task, obstacle, motion, outcome, seed, duration, size")
    d.add_argument("dir", nargs="?", default="datasets")
    d.add_argument("--where", action="append", default=[], metavar="FIELD=VALUE",
                   help="filter, e.g. task=pick_place outcome=collision (repeatable)")
    d.add_argument("--json", action="store_true")
    d = dsub.add_parser("show", help="one log's episodes and its manifest entry")
    d.add_argument("name", help="a log in the folder (file name or path)")
    d.add_argument("dir", nargs="?", default="datasets")
    d.add_argument("--json", action="store_true")
    d = dsub.add_parser("bless", help="regenerate the golden episodes (when a change is meant to alter them)")
    d.add_argument("dir", nargs="?", default="datasets")
    d.add_argument("--only", action="append", default=[], metavar="NAME", help="only this golden episode")
    d.add_argument("--json", action="store_true")
    p.set_defaults(func=_run("replay.datasets", "cmd_datasets"))


def _run(module: str, name: str):
    """A handler that imports ``module`` only when its verb runs."""

    def run(args: argparse.Namespace) -> int:
        import importlib

        return getattr(importlib.import_module(module), name)(args)

    return run


def cmd_info(args: argparse.Namespace) -> int:
    from replay.info import log_info

    info = log_info(args.log)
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

