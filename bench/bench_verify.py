"""Benchmark ``twincell verify``: how many times faster than real time it re-runs a session log.

Usage: ``python bench/bench_verify.py [LOG] [--repeat N] [--json]`` with the project root importable.
Without LOG it records one first: a ground-truth pick_place session of two episodes (about 64 s of cell
time, ``twincell session --task pick_place --episodes 2 --ground-truth``). Goal (issue 6): verify on a
60-second session log at least 50× faster than real time (no rendering needed for the planner and the
twin re-run).

Real time is the cell time the log covers (20 Hz control periods; a lockstep session's wall clock
says how fast the recording machine was, not how long the cell ran). Three figures, each the best of
``--repeat`` runs after the log is loaded (loading is reported apart):
- ``twin+planner``: the twin and the planner re-run on their logged inputs (the issue's measure);
- ``twin+planner+plant``: also the physics re-simulation of the plant from the logged commands;
- ``per core``: each core alone, ms per message checked.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from twincell.spec import CellSpec

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

try:
    from capture.session import SessionConfig, run_session
    from replay.logged import LoggedSession
    from replay.verify import verify
except ImportError as exc:  # pragma: no cover - only when run from the wrong place
    sys.exit(f"bench_verify: cannot import the project ({exc}); pip install -e . or set PYTHONPATH=<repo root>")

GOAL = 50.0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("log", nargs="?", help="a session log (default: record a 64 s ground-truth session)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    path = args.log
    if path is None:
        path = str(Path(tempfile.mkdtemp(prefix="bench_verify_")) / "pp.mcap")
        print(f"recording {path} (two ground-truth pick_place episodes)...", file=sys.stderr)
        run_session(SessionConfig(spec=CellSpec(task="pick_place"), episodes=2, record=path, ground_truth=True),
                    progress=lambda _: None)
    began = time.perf_counter()
    log = LoggedSession(path, images=False)
    load_s = time.perf_counter() - began
    cell_s = log.cell_seconds
    verify(path, ("twin", "planner"), log=log)  # warm: imports, the policy, the cells' first build

    def best(cores: tuple[str, ...]) -> tuple[float, int, bool]:
        runs = [verify(path, cores, log=log) for _ in range(args.repeat)]
        return min(r.seconds for r in runs), runs[0].messages_checked, all(r.identical for r in runs)

    figures = {}
    for name, cores in (("twin+planner", ("twin", "planner")), ("twin+planner+plant", ("twin", "planner", "plant"))):
        seconds, checked, identical = best(cores)
        figures[name] = {"seconds": round(seconds, 3), "speed": round(cell_s / seconds, 1), "messages": checked,
                         "identical": identical}
    per_core = {}
    for core in ("twin", "planner", "plant"):
        seconds, checked, _ = best((core,))
        per_core[core] = {"seconds": round(seconds, 3), "ms_per_message": round(1e3 * seconds / max(checked, 1), 3)}
    report = {"log": path, "cell_seconds": round(cell_s, 2), "load_seconds": round(load_s, 3), "goal": GOAL,
              "figures": figures, "per_core": per_core, "cpu": os.cpu_count()}
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{path}: {cell_s:.1f} s of cell time, loaded in {load_s:.2f} s")
    for name, f in figures.items():
        mark = "meets" if f["speed"] >= GOAL else "misses"
        print(f"  {name:<20}{f['seconds']:>7.2f} s  {f['speed']:>6.1f}× real time  ({mark} the {GOAL:.0f}× goal; "
              f"{f['messages']} messages, identical: {f['identical']})")
    for core, c in per_core.items():
        print(f"  {core:<20}{c['seconds']:>7.2f} s  {c['ms_per_message']:.3f} ms a message")
    return 0


if __name__ == "__main__":
    sys.exit(main())
