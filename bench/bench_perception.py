"""Benchmark perception: frames per second of ``perceive`` on 640x480 noisy frames of every task with the
obstacle in view (rendering is done first and not timed), and where the time goes, stage by stage.

Usage: ``python bench/bench_perception.py [--json] [--frames N] [--repeat R] [--motion 1d|2d|3d]
[--refine icp|gauss-newton]`` with the
project root importable (installed editable, or ``PYTHONPATH=.``). Needs a Vulkan device (lavapipe is
enough) to render the frames. The target is 12 fps for the whole perception of one frame (goal 30); the
live path's latency goal (issue 5) wants it well under 20 ms.

Stages (each frame's time is split by timing the stage functions where perception's modules call them;
``other`` is the rest): ``mask`` (world heights, workspace, robot exclusion, colour classes, depth edges:
``masks._masks``), ``cloud`` (each mask's Open3D cloud, voxel-thinned: ``fitting._cloud``),
``registration`` (global search, Open3D ICP, outline refinement and the plate fits), ``labels`` (the top-10
view scores per model).
The per-frame figures are medians over the frames; ``fps`` is frames over total time; the ``cpu`` figures
are the same from this process's CPU time (other load on a shared machine inflates wall-clock time, not
these). Perception runs Open3D on one thread (deterministic, and faster for these small clouds).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

import numpy as np

try:
    import capture.perception.core as core
    import capture.perception.fitting as fitting
    import capture.perception.tracking as tracking
    from capture.perception import DepthNoise, PerceptionConfig, SapienCameraSource, perceive
    from capture.perception.evaluate import robot_boxes
    from twin.cell import Cell, CellConfig
except ImportError as exc:  # pragma: no cover - only when run from the wrong place
    sys.exit(f"bench_perception: cannot import the project ({exc}); pip install -e . or set PYTHONPATH=<repo root>")

TASKS = ("pick_place", "drawer_open", "light_switch", "button_press", "cube_push")
TARGET_FPS, GOAL_FPS = 12.0, 30.0
STAGES = {"mask": ("_masks",), "cloud": ("_cloud",),
          "registration": ("fit_model", "fit_plate", "plate_view", "_outline", "_mount_levers"),
          "labels": ("label_score",)}
CALLERS = (core, tracking, fitting)  # the modules that call the stage functions, each through its own name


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


class _StageClock:
    """Wraps the stage functions with timers where perception's modules call them (perception itself has
    no clock)."""

    def __init__(self) -> None:
        self.spent: dict[str, float] = defaultdict(float)
        self._saved = []
        for stage, names in STAGES.items():
            for name in names:
                callers = [module for module in CALLERS if hasattr(module, name)]
                if not callers:
                    raise AttributeError(f"no perception module calls the stage function {name!r}")
                for module in callers:
                    fn = getattr(module, name)
                    self._saved.append((module, name, fn))
                    setattr(module, name, self._timed(stage, fn))

    def _timed(self, stage, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.spent[stage] += time.perf_counter() - t0
        return timed

    def take(self) -> dict[str, float]:
        out, self.spent = dict(self.spent), defaultdict(float)
        return out

    def close(self) -> None:
        for module, name, fn in self._saved:
            setattr(module, name, fn)


def measure(frames, config: PerceptionConfig, repeat: int) -> dict:
    """Time ``perceive`` on the frames (after one warm-up call); per-stage medians in ms."""
    perceive(frames[0][0], config, exclude_boxes=frames[0][1])  # warm-up (ray cache, model clouds)
    clock = _StageClock()
    try:
        times, cpu, stages = [], [], defaultdict(list)
        for _ in range(repeat):
            for frame, boxes in frames:
                clock.take()
                c0, t0 = time.process_time(), time.perf_counter()
                perceive(frame, config, exclude_boxes=boxes)
                dt = time.perf_counter() - t0
                cpu.append(time.process_time() - c0)
                spent = clock.take()
                times.append(dt)
                for stage in STAGES:
                    stages[stage].append(spent.get(stage, 0.0))
                stages["other"].append(dt - sum(spent.values()))
    finally:
        clock.close()
    t, c = np.asarray(times), np.asarray(cpu)
    return {"fps": float(1.0 / t.mean()), "ms_median": float(np.median(t) * 1e3),
            "ms_p95": float(np.percentile(t, 95) * 1e3), "ms_max": float(t.max() * 1e3),
            "cpu_ms_median": float(np.median(c) * 1e3), "cpu_ms_p95": float(np.percentile(c, 95) * 1e3),
            "cpu_fps": float(1.0 / c.mean()),
            "stages_ms": {k: float(np.median(v) * 1e3) for k, v in stages.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=10, help="frames rendered per task (default 10)")
    ap.add_argument("--repeat", type=int, default=2, help="passes over the frames (default 2)")
    ap.add_argument("--motion", choices=("1d", "2d", "3d"), default="1d")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--refine", choices=("icp", "gauss-newton"), default="icp",
                    help="targets' refinement after the global search (default: Open3D ICP)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.repeat < 1:
        ap.error("--frames and --repeat must be at least 1")
    config = PerceptionConfig(refine=args.refine)
    rows = {task: measure(_frames(task, args.frames, args.motion, args.seed), config, args.repeat) for task in TASKS}
    all_fps = float(len(TASKS) / sum(1.0 / r["fps"] for r in rows.values()))
    all_cpu_fps = float(len(TASKS) / sum(1.0 / r["cpu_fps"] for r in rows.values()))
    all_ms = {k: float(np.mean([r["stages_ms"][k] for r in rows.values()])) for k in (*STAGES, "other")}
    report = {"fps": all_fps, "cpu_fps": all_cpu_fps, "target_fps": TARGET_FPS, "goal_fps": GOAL_FPS, "tasks": rows, "stages_ms": all_ms,
              "width": 640, "height": 480, "motion": args.motion}
    if args.json:
        print(json.dumps(report))
    else:
        print(f"perception on 640x480 noisy frames, {args.frames} frames x {args.repeat} per task, {args.motion} motion "
              "(rendering not timed)")
        head = " ".join(f"{k:>12}" for k in (*STAGES, "other"))
        print(f"  {'task':<14}{'fps':>6} {'median':>7} {'p95':>6} {'max':>6}  cpu: {'fps':>5} {'median':>6} {'p95':>5}"
              f"   stage medians (ms): {head}")
        for task, r in rows.items():
            st = " ".join(f"{r['stages_ms'][k]:>12.1f}" for k in (*STAGES, "other"))
            print(f"  {task:<14}{r['fps']:>6.1f} {r['ms_median']:>7.1f} {r['ms_p95']:>6.1f} {r['ms_max']:>6.1f}       "
                  f"{r['cpu_fps']:>5.1f} {r['cpu_ms_median']:>6.1f} {r['cpu_ms_p95']:>5.1f}                       {st}")
        verdict = "meets" if all_fps >= TARGET_FPS else "misses"
        st = " ".join(f"{all_ms[k]:>12.1f}" for k in (*STAGES, "other"))
        print(f"  {'all tasks':<14}{all_fps:>6.1f}                      {all_cpu_fps:>5.1f}"
              f"                                     {st}")
        print(f"  ({verdict} the {TARGET_FPS:.0f} fps target; goal {GOAL_FPS:.0f}; ms are wall-clock medians, cpu: this "
              "process's CPU time, which other load on the machine does not inflate)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
