"""``twincell explain``: the planner's decision at a time, and the chain of messages behind it.

    twincell explain datasets/collision.mcap --at 0.6
"""

from __future__ import annotations

import argparse
import json
import sys

from replay.explain import explain, switch_name
from twincell.verbs.options import log_file

HELP = "the planner's decision at a time and the chain of messages behind it"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("explain", help=HELP)
    p.add_argument("log", type=log_file)
    p.add_argument("--at", type=float, required=True, metavar="SECONDS",
                   help="cell time from the log's start (the decision in force then)")
    p.add_argument("--episode", type=int, help="count --at from this episode's start instead")
    p.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    report = explain(args.log, args.at, args.episode)
    for warning in report.pop("warnings"):
        print(f"twincell explain: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"episode {report['episode']}, cell time {report['cell_time']:.2f} s, step {report['step']}: "
          f"mode {report['mode']}, stage {report['stage']} — {report['why']}")
    _print_tree(report["decision"], 1)
    if report["command"]:
        c = report["command"]
        m = c["message"]
        print(f"  → {_label(c)}: joints {_fmt(m.get('joint_targets', []))}, gripper "
              f"{'open' if m.get('gripper_open') else 'closed'}{', HOLD' if m.get('hold') else ''}")
    if report["executed_in"]:
        e = report["executed_in"]
        print(f"    → executed: {_label(e)}, step {e['message'].get('step', 0)}, joints "
              f"{_fmt(e['message'].get('joint_positions', []))}")
    return 0


def _label(node: dict) -> str:
    return f"{node['topic'].split('/', 2)[2]} #{node['sequence']}"


def _print_tree(node: dict, depth: int) -> None:
    pad = "  " * depth + ("← " if depth > 1 else "")
    if node.get("missing"):
        print(f"{pad}{_label(node)}: not in the log")
        return
    print(f"{pad}{_label(node)}: {_summary(node['topic'].split('/', 2)[2], node['message'])}")
    for child in node.get("inputs", []):
        _print_tree(child, depth + 1)


def _summary(suffix: str, m: dict) -> str:
    def num(key: str) -> float:  # JSON carries infinities as strings
        return float(m.get(key, 0))

    def seen(key: str) -> str:
        return "seen" if m.get(key) else "not seen"

    if suffix == "planner/decision":
        extra = (f", action {_fmt(m['action'])}" if m.get("action") else f", halt: {m['halt_reason']}"
                 if m.get("halt_reason") else f", phase {m.get('phase', '')}")
        return (f"{m.get('mode', '')}, D_ro {num('d_ro'):.3f} m, {switch_name(m.get('task_zone'))} "
                f"{num('d_t'):.3f} m, reward {num('reward'):.3f}{extra}")
    if suffix == "twin/state":
        return (f"D_ro {num('d_ro'):.3f} m, D_gt {num('d_gt'):.3f} m, stage {m.get('stage', 0)}, target "
                f"{seen('target_seen')}, obstacle {seen('obstacle_seen')}, perception age {num('perception_age'):.2f} s")
    if suffix in ("perception/detections", "plant/truth"):
        found = ", ".join(f"{d.get('label')} ({float(d.get('score', 0)):.2f}) at "
                          f"{_fmt(d.get('pose', {}).get('m', [0] * 16)[3::4][:3])}" for d in m.get("detections", []))
        unknown = f"; {len(m['unknown'])} unknown" if m.get("unknown") else ""
        return f"frame {m.get('camera_sequence', 0)}: {found or 'nothing'}{unknown}{'; HALT' if m.get('halt') else ''}"
    if suffix == "robot/state":
        return f"step {m.get('step', 0)}, joints {_fmt(m.get('joint_positions', []))}, gripper {num('gripper_width'):.3f} m"
    if suffix in ("camera/color", "camera/depth"):
        return f"{m.get('width')}x{m.get('height')} {m.get('encoding')}"
    if suffix == "tf":
        return f"{len(m.get('transforms', []))} frames"
    return ", ".join(f"{k}={v}" for k, v in list(m.items())[:4])


def _fmt(values) -> str:
    return "[" + ", ".join(f"{float(v):.3f}" for v in values) + "]"
