"""Benchmark perception: frames per second of ``perceive`` on 640x480 noisy frames of every task with the
obstacle in view (rendering is done first and not timed).

Usage: ``python bench/bench_perception.py [--json] [--frames N] [--repeat R] [--motion 1d|2d|3d]`` with the
project root importable (installed editable, or ``PYTHONPATH=.``). Needs a Vulkan device (lavapipe is
enough) to render the frames. The target is 12 fps for the whole perception of one frame (goal 30).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

try:
    from capture.perception import DepthNoise, PerceptionConfig, SapienCameraSource, perceive
    from capture.perception.evaluate import robot_boxes
    from twin.cell import Cell, CellConfig
except ImportError as exc:  # pragma: no cover - only when run from the wrong place
    sys.exit(f"bench_perception: cannot import the project ({exc}); pip install -e . or set PYTHONPATH=<repo root>")

TASKS = ("pick_place", "drawer_open", "light_switch", "button_press", "cube_push")
TARGET_FPS, GOAL_FPS = 12.0, 30.0


def _frames(task: str, n: int, motion: str, seed: int):
    cell = Cell(CellConfig(task=task, obstacle="plate", motion=motion, render=True))
    source = SapienCameraSource(cell, DepthNoise(), seed=seed)
    state = cell.reset(seed)
    out = []
    for _ in range(n):
        for _ in range(3):
            state = cell.step(state.qpos, True)
        out.append((source.read(), robot_boxes(cell)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10, help="frames rendered per task (default 10)")
    ap.add_argument("--repeat", type=int, default=2, help="passes over the frames (default 2)")
    ap.add_argument("--motion", choices=("1d", "2d", "3d"), default="1d")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeat < 1:
        ap.error("--frames and --repeat must be at least 1")
    config = PerceptionConfig()
    rows = {}
    for task in TASKS:
        frames = _frames(task, args.frames, args.motion, args.seed)
        perceive(frames[0][0], config, exclude_boxes=frames[0][1])  # warm-up (ray cache)
        times = []
        for _ in range(args.repeat):
            for frame, boxes in frames:
                t0 = time.perf_counter()
                perceive(frame, config, exclude_boxes=boxes)
                times.append(time.perf_counter() - t0)
        t = np.asarray(times)
        rows[task] = {"fps": float(1.0 / t.mean()), "ms_median": float(np.median(t) * 1e3),
                      "ms_p95": float(np.percentile(t, 95) * 1e3)}
    all_fps = float(len(TASKS) / sum(1.0 / r["fps"] for r in rows.values()))
    report = {"fps": all_fps, "target_fps": TARGET_FPS, "goal_fps": GOAL_FPS, "tasks": rows,
              "width": 640, "height": 480}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"perception on 640x480 noisy frames, {args.frames} frames x {args.repeat} per task (rendering not timed)")
        for task, r in rows.items():
            print(f"  {task:<14}{r['fps']:>7.1f} fps   median {r['ms_median']:.1f} ms   p95 {r['ms_p95']:.1f} ms")
        verdict = "meets" if all_fps >= TARGET_FPS else "misses"
        print(f"  all tasks     {all_fps:>7.1f} fps   ({verdict} the {TARGET_FPS:.0f} fps target; goal {GOAL_FPS:.0f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
