"""A live session's figures from its log: messages lost (the recorder's counts against the publishers'),
recording throughput, and the latency from a camera frame to the planner's command.

Latency: for each camera frame, the first robot command whose provenance reaches it (command → twin
state → the obstacle's detections, in realtime, or the frame's detections → frame): the command's
publish time minus the frame's (when the first of its images was put on the bus), both from the
publishers' clocks (each sample's attachment; one machine, one clock: the recorder's receive times
would add its own delays), and the stages in between; beside it, frame → the frame's whole detections
(targets included). Records a fresh realtime session (20 Hz, 12 Hz 640×480 RGB-D, images recorded) of
at least ``--seconds`` unless given a log::

    python bench/bench_session.py                          # a session of >= 120 s of wall clock, then its figures
    python bench/bench_session.py --log session.mcap --json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from capture.logfile import LogReader  # noqa: E402
from capture.messages import Detections, RobotCommand, TwinState  # noqa: E402
from twincell.spec import CellSpec  # noqa: E402


def frame_latencies(log: str | Path) -> dict:
    """Per-frame latencies (ms) and the stages between, from one log: frame -> command through the
    obstacle's detections where the twin rested on them (realtime), else through the frame's detections;
    and frame -> the frame's whole detections."""
    times: dict[tuple[str, int], int] = {}
    twins: dict[int, TwinState] = {}
    found: dict[str, dict[int, Detections]] = {"perception/detections": {}, "perception/obstacle": {}}
    commands: list[tuple[int, RobotCommand]] = []
    for m in LogReader(log).messages():
        suffix = m.topic.split("/", 2)[2]
        times[(suffix, m.sequence)] = m.publish_time
        if suffix == "twin/state":
            twins[m.sequence] = TwinState.FromString(m.data)
        elif suffix in found:
            found[suffix][m.sequence] = Detections.FromString(m.data)
        elif suffix == "robot/command":
            commands.append((m.sequence, RobotCommand.FromString(m.data)))
    rows, seen, vias = [], set(), set()
    for seq, cmd in commands:
        twin_seq = next((i.sequence for i in cmd.header.inputs if i.topic.endswith("/twin/state")), None)
        twin = twins.get(twin_seq)
        if twin is None:
            continue
        refs = {i.topic.split("/", 2)[2]: i.sequence for i in twin.header.inputs}
        via = "perception/obstacle" if "perception/obstacle" in refs else "perception/detections"
        det = found[via].get(refs.get(via))
        if det is None or det.camera_sequence in seen or ("camera/color", det.camera_sequence) not in times:
            continue
        seen.add(det.camera_sequence)
        vias.add(via)
        t_frame, t_det = _frame_time(times, det.camera_sequence), times[(via, refs[via])]
        rows.append({"frame_to_command": times[("robot/command", seq)] - t_frame, "perception": t_det - t_frame,
                     "twin": times[("twin/state", twin_seq)] - t_det,
                     "planner": times[("robot/command", seq)] - times[("twin/state", twin_seq)]})
    if not rows:
        raise SystemExit(f"{log}: no command rests on a camera frame (was perception in the loop?)")
    whole = [times[("perception/detections", n)] - _frame_time(times, d.camera_sequence)
             for n, d in found["perception/detections"].items() if ("camera/color", d.camera_sequence) in times]
    out = {"frames": len(rows), "via": "obstacle" if "perception/obstacle" in vias else "whole"}
    for key, v in [*((k, [r[k] for r in rows]) for k in rows[0]), ("frame_to_detections", whole)]:
        v = np.array(v) / 1e6
        out[key + "_ms"] = {"p50": round(float(np.percentile(v, 50)), 2), "p99": round(float(np.percentile(v, 99)), 2),
                            "max": round(float(v.max()), 2)}
    return out


def _frame_time(times: dict[tuple[str, int], int], camera_sequence: int) -> int:
    """When a frame was put on the bus: the first of its images."""
    return min(times.get((k, camera_sequence), times[("camera/color", camera_sequence)])
               for k in ("camera/color", "camera/depth"))


def accounting(log: str | Path) -> dict:
    """The recorder's counts in the log, summed, and per topic where anything was lost or malformed."""
    counts = LogReader(log).counts()
    total = {"published": 0, "received": 0, "lost": 0, "malformed": 0}
    for c in counts.values():
        for k in total:
            total[k] += int(c.get(k) or 0)
    bad = {t: c for t, c in counts.items() if int(c.get("lost") or 0) or int(c.get("malformed") or 0)}
    return {**total, "topics_with_loss": bad}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--log", help="a session log (default: record a session now)")
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--seconds", type=float, default=120.0, help="wall clock the recorded session lasts at least")
    parser.add_argument("--clock", default="realtime", choices=("realtime", "lockstep"))
    parser.add_argument("--cpu-latency", type=int, default=0, metavar="US",
                        help="the CPU wake-up latency the frame -> command path asks for (-1: none; session --help)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    log, session = args.log, {}
    if log is None:
        import time

        from capture.session import SessionConfig, run_session

        log = str(Path(tempfile.mkdtemp()) / "session.mcap")
        episodes = max(1, int(args.seconds // 60) + 1)  # a pick_place episode lasts 15-75 s of cell time
        t0 = time.time()
        summary = run_session(SessionConfig(spec=CellSpec(task=args.task), episodes=episodes, record=log, clock=args.clock, cpu_latency_us=args.cpu_latency),
                              progress=(lambda _: None) if args.json else print)
        rec = summary["recorder"] or {}
        session = {"wall_s": round(time.time() - t0, 1), "episodes": summary["episodes"],
                   "recorded_mb": round(rec.get("bytes", 0) / 1e6, 1), "record_mb_per_s": rec.get("mb_per_s"),
                   "recorder_duration_s": rec.get("duration_s")}
    result = {"log": log, **session, "accounting": accounting(log), **frame_latencies(log)}
    if args.json:
        print(json.dumps(result))
    else:
        a = result["accounting"]
        if session:
            print(f"session: {session['wall_s']} s of wall clock, {session['recorded_mb']} MB recorded "
                  f"({session['record_mb_per_s']} MB/s)")
        print(f"messages: {a['published']} published, {a['received']} received, {a['lost']} lost, "
              f"{a['malformed']} malformed" + (f"; loss on {sorted(a['topics_with_loss'])}" if a["topics_with_loss"] else ""))
        print(f"{result['frames']} frames, {log}; commands rest on the frame's {result['via']} detections")
        for key in ("frame_to_command_ms", "perception_ms", "twin_ms", "planner_ms", "frame_to_detections_ms"):
            r = result[key]
            print(f"  {key[:-3]:<18} p50 {r['p50']:7.2f} ms   p99 {r['p99']:7.2f} ms   max {r['max']:7.2f} ms")
        print("goal: frame to command p99 <= 20 ms (stretch 10 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
