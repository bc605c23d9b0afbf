"""Latency from a camera frame to the planner's command, measured from a session log's stamps.

For each camera frame, the first robot command whose provenance reaches it (command → twin state →
detections → frame) gives the latency: the command's log time minus the frame's, both stamped by the
recorder's clock as they arrived. The stages in between show where the time goes. Records a fresh
session unless given a log::

    python bench/bench_latency.py                          # records 1 pick_place episode, then measures
    python bench/bench_latency.py --log session.mcap --json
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


def frame_latencies(log: str | Path) -> dict:
    """Per-frame latencies (ms) and the stages between, from one log."""
    times: dict[tuple[str, int], int] = {}
    twins: dict[int, TwinState] = {}
    detections: dict[int, Detections] = {}
    commands: list[tuple[int, RobotCommand]] = []
    for m in LogReader(log).messages():
        suffix = m.topic.split("/", 2)[2]
        times[(suffix, m.sequence)] = m.log_time
        if suffix == "twin/state":
            twins[m.sequence] = TwinState.FromString(m.data)
        elif suffix == "perception/detections":
            detections[m.sequence] = Detections.FromString(m.data)
        elif suffix == "robot/command":
            commands.append((m.sequence, RobotCommand.FromString(m.data)))
    rows, seen = [], set()
    for seq, cmd in commands:
        twin_seq = next((i.sequence for i in cmd.header.inputs if i.topic.endswith("/twin/state")), None)
        twin = twins.get(twin_seq)
        if twin is None:
            continue
        det_seq = next((i.sequence for i in twin.header.inputs if i.topic.endswith("/perception/detections")), None)
        det = detections.get(det_seq)
        if det is None or det.camera_sequence in seen or ("camera/color", det.camera_sequence) not in times:
            continue
        seen.add(det.camera_sequence)
        t_frame = times[("camera/color", det.camera_sequence)]
        rows.append({"frame_to_command": times[("robot/command", seq)] - t_frame,
                     "perception": times[("perception/detections", det_seq)] - t_frame,
                     "twin": times[("twin/state", twin_seq)] - times[("perception/detections", det_seq)],
                     "planner": times[("robot/command", seq)] - times[("twin/state", twin_seq)]})
    if not rows:
        raise SystemExit(f"{log}: no command rests on a camera frame (was perception in the loop?)")
    out = {"frames": len(rows)}
    for key in rows[0]:
        v = np.array([r[key] for r in rows]) / 1e6
        out[key + "_ms"] = {"p50": round(float(np.percentile(v, 50)), 2), "p99": round(float(np.percentile(v, 99)), 2),
                            "max": round(float(v.max()), 2)}
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--log", help="a session log (default: record one pick_place episode now)")
    parser.add_argument("--task", default="pick_place")
    parser.add_argument("--clock", default="realtime", choices=("realtime", "lockstep"))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    log = args.log
    if log is None:
        from capture.session import SessionConfig, run_session

        log = str(Path(tempfile.mkdtemp()) / "latency.mcap")
        run_session(SessionConfig(task=args.task, episodes=1, record=log, clock=args.clock),
                    progress=(lambda _: None) if args.json else print)
    result = {"log": log, **frame_latencies(log)}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{result['frames']} frames, {log}")
        for key in ("frame_to_command_ms", "perception_ms", "twin_ms", "planner_ms"):
            r = result[key]
            print(f"  {key[:-3]:<18} p50 {r['p50']:7.2f} ms   p99 {r['p99']:7.2f} ms   max {r['max']:7.2f} ms")
        print("goal: frame to command p99 <= 20 ms (stretch 10 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
