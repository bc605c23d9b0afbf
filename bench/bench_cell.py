"""Benchmark the cell: physics steps per second with the arm moving (one core), batched IK solves per
second, and 640x480 colour+depth frames per second rendered on the CPU.

Usage: ``python bench/bench_cell.py [--json] [--seconds S] [--no-render]``. Goals (issue 2): >= 10,000
physics steps/s, >= 100,000 IK solves/s, >= 12 frames/s.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from planning import kinematics, zu3  # noqa: E402
from twin.cell import Cell, CellConfig  # noqa: E402


def physics_steps_per_second(seconds: float) -> dict:
    """The arm sweeps a joint-space sinusoid at 20 Hz commands; every physics substep moves the
    obstacle, drives the joints and checks contacts. Reported with and without the per-command state."""
    cell = Cell(CellConfig(task="pick_place", obstacle="plate"))
    cell.reset(0)
    n = cell.config.substeps
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        q = zu3.HOME_Q + 0.3 * np.sin(0.05 * steps / n + np.arange(6))
        cell.step(q, bool((steps // (n * 20)) % 2))
        steps += n
    with_state = steps / (time.perf_counter() - start)
    # The physics loop alone (what cell.step does per substep, without the per-command state).
    scene, body = cell.scene, cell._obstacle_body
    import sapien

    k, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        q = zu3.HOME_Q + 0.3 * np.sin(0.05 * k / n + np.arange(6))
        cell._set_targets(np.concatenate([q, [0.0, 0.0]]))
        body.set_kinematic_target(sapien.Pose(cell.motion.position(k / 240.0)))
        scene.step()
        cell._robot_touches_obstacle()
        k += 1
    return {"physics_steps_per_s": k / (time.perf_counter() - start), "physics_steps_per_s_with_state": with_state}


def ik_solves_per_second(seconds: float) -> float:
    rng = np.random.default_rng(0)
    q = rng.uniform(np.maximum(zu3.LOWER, -np.pi), np.minimum(zu3.UPPER, np.pi), size=(20000, 6))
    poses = kinematics.fk(q)
    solved, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        kinematics.ik_batch(poses)
        solved += len(poses)
    return solved / (time.perf_counter() - start)


def render_fps(seconds: float) -> dict:
    cell = Cell(CellConfig(task="pick_place", obstacle="plate", render=True))
    state = cell.reset(0)
    t0 = time.perf_counter()
    cell.render()  # first frame compiles shaders
    first = time.perf_counter() - t0
    # Time of rendering alone, excluding the physics step between frames.
    frames, spent = 0, 0.0
    while spent < seconds:
        cell.step(state.qpos, True)
        t = time.perf_counter()
        cell.render()
        spent += time.perf_counter() - t
        frames += 1
    return {"render_fps_640x480": frames / spent, "first_frame_s": first}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--no-render", action="store_true")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    out = physics_steps_per_second(args.seconds)
    out["ik_solves_per_s"] = ik_solves_per_second(args.seconds)
    if not args.no_render:
        out.update(render_fps(args.seconds))
    if args.json:
        print(json.dumps(out))
        return
    print(f"physics steps/s, arm moving, one core:      {out['physics_steps_per_s']:>10,.0f}   (goal >= 10,000)")
    print(f"  ... including per-command state and D_ro: {out['physics_steps_per_s_with_state']:>10,.0f}")
    print(f"batched IK solves/s, one core:              {out['ik_solves_per_s']:>10,.0f}   (goal >= 100,000)")
    if "render_fps_640x480" in out:
        print(f"640x480 colour+depth frames/s (CPU):        {out['render_fps_640x480']:>10.1f}   (goal >= 12)"
              f"   first frame {out['first_frame_s']:.1f} s")


if __name__ == "__main__":
    main()
