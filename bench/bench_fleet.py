"""Benchmark a fleet of logs: the catalog from summaries, ``verify DIR`` locally and on Ray, one log split by episode.

Usage: ``python bench/bench_fleet.py [--log LOG] [--logs N] [--jobs J] [--skip-ray] [--only PART] [--json]`` with the
project root importable (run it under the numerics profile, as ``twincell`` runs: ``python -m twincell.numerics
exec -- python bench/bench_fleet.py``). Three figures (issue 19):

- ``catalog``: ``datasets list`` over N logs (copies of the golden logs in ``datasets/`` under new names),
  today's record-by-record scanner (``--scan``) against the summary path, best of ``--repeat``; the
  rows must be equal. Also over N copies of the 5-episode log of the third figure (many chunks, few of
  them with episode events).
- ``verify DIR``: N golden logs, every core, on J local processes and on a J-CPU Ray head that the
  benchmark starts on loopback (``replay.fleet.local_ray_head``: ``ray start --head``, as
  ``tests/learn/test_tune_ray.py`` does), in logs/s; every log must be identical. The time includes
  each worker's first load of the cores' libraries and the policy; the Ray head's start is apart.
- ``one log``: verify × real time of a 5-episode log with the plant re-simulated (twin, planner, plant;
  and the plant alone), in 1 process and in J, the plant's episodes split over them and not (before this
  change: one process per core). Beside the wall clock, the CPU seconds of the busiest process (this
  one's plus its busiest worker's): what the run takes on J cores nobody else uses. Without ``--log`` it records one first: ``twincell session --task
  pick_place --episodes 5 --ground-truth`` (the plant re-run is the same with perception in the loop).

The machine's load average is printed with the figures: on a shared machine the parallel figures say
what the other jobs left.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

try:
    from capture.session import SessionConfig, run_session
    from replay.datasets import catalog
    from replay.fleet import local_ray_head
    from replay.logged import LoggedSession
    from replay.verify import verify, verify_logs
    from twincell.spec import CellSpec
except ImportError as exc:  # pragma: no cover - only when run from the wrong place
    sys.exit(f"bench_fleet: cannot import the project ({exc}); pip install -e . or set PYTHONPATH=<repo root>")

DATASETS = Path(__file__).resolve().parents[1] / "datasets"


def _copies(sources: list[Path], n: int, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        src = sources[i % len(sources)]
        out.append(folder / f"{src.stem}_{i:03d}.mcap")
        shutil.copy(src, out[-1])
    return out


def _best(fn, repeat: int) -> tuple[float, object]:
    best, value = float("inf"), None
    for _ in range(repeat):
        began = time.perf_counter()
        value = fn()
        best = min(best, time.perf_counter() - began)
    return best, value


def bench_catalog(folder: Path, repeat: int) -> dict:
    catalog(folder)  # warm: imports, the page cache
    scan_s, scanned = _best(lambda: catalog(folder, scan=True), repeat)
    fast_s, fast = _best(lambda: catalog(folder), repeat)
    logs = len(list(folder.glob("*.mcap")))
    return {"logs": logs, "mb": round(sum(p.stat().st_size for p in folder.glob("*.mcap")) / 1e6, 1),
            "scan_s": round(scan_s, 3), "summary_s": round(fast_s, 3), "faster": round(scan_s / fast_s, 1),
            "same_rows": scanned == fast}


def bench_verify_dir(paths: list[Path], jobs: int, ray: bool) -> dict:
    out = {}
    began, cpu = time.perf_counter(), os.times()
    local = verify_logs(paths, jobs=jobs)
    seconds, after = time.perf_counter() - began, os.times()
    children = (after.children_user + after.children_system) - (cpu.children_user + cpu.children_system)
    out["local"] = {"processes": jobs, "seconds": round(seconds, 2), "logs_per_s": round(len(paths) / seconds, 2),
                    "identical": sum(r.ok and r.value.identical for r in local),
                    "cpu_s_per_log": round(children / len(paths), 3),
                    "logs_per_s_free_cores": round(jobs * len(paths) / children, 2) if children else None}
    if ray:
        began = time.perf_counter()
        with local_ray_head(num_cpus=jobs) as address:
            head_s = time.perf_counter() - began
            began = time.perf_counter()
            remote = verify_logs(paths, ray_address=address)
            seconds = time.perf_counter() - began
        out["ray"] = {"cpus": jobs, "seconds": round(seconds, 2), "logs_per_s": round(len(paths) / seconds, 2),
                      "identical": sum(r.ok and r.value.identical for r in remote), "head_start_s": round(head_s, 1)}
    return out


class _BusyProcesses:
    """CPU seconds each of verify's worker processes spends on each task, and this process's: on a shared
    machine the wall clock says what the other jobs left (with the kernel's autogroups, a session's
    processes share one session's CPU, however many there are), the busiest process says what the split
    does. It wraps ``replay.verify._worker`` (forked workers inherit the wrapper), one line a task."""

    def __init__(self, folder: Path) -> None:
        import replay.verify as module

        self.module, self.real, self.file = module, module._worker, folder / "busy.txt"
        real, file = self.real, self.file

        def timed(task):
            began = time.process_time()
            out = real(task)
            with open(file, "a") as f:
                f.write(f"{os.getpid()} {time.process_time() - began}\n")
            return out

        timed.__module__, timed.__qualname__ = real.__module__, real.__qualname__  # pickled by reference
        module._worker = timed

    def measure(self, fn) -> tuple[float, float, list[float], float, object]:
        """(wall s, busiest process's CPU s, each task's CPU s, this process's CPU s, fn's value)."""
        self.file.unlink(missing_ok=True)
        wall, cpu = time.perf_counter(), time.process_time()
        value = fn()
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        per_pid: dict[str, float] = {}
        tasks = []
        if self.file.exists():
            for line in self.file.read_text().splitlines():
                pid, seconds = line.split()
                per_pid[pid] = per_pid.get(pid, 0.0) + float(seconds)
                tasks.append(float(seconds))
        return wall, cpu + max(per_pid.values(), default=0.0), tasks, cpu, value

    def close(self) -> None:
        self.module._worker = self.real


def _makespan(tasks: list[float], cores: int) -> float:
    """The tasks, longest first (as verify orders them, by its estimate), each to whichever of ``cores``
    free processes is idle first (as a pool does): when the last one ends."""
    free = [0.0] * cores
    for t in sorted(tasks, reverse=True):
        free[free.index(min(free))] += t
    return max(free, default=0.0)


def bench_one_log(path: str, jobs: int, repeat: int, folder: Path) -> dict:
    log = LoggedSession(path, images=False)
    verify(path, ("twin", "planner"), log=log, workers=1)  # warm: imports, the policy, the cells' first build
    configs = [(cores, workers, split) for cores in (("twin", "planner", "plant"), ("plant",))
               for workers, split in ((1, False), (jobs, False), (jobs, True))]
    runs: dict[tuple, list] = {c: [] for c in configs}
    busy = _BusyProcesses(folder)
    try:
        for _ in range(repeat):  # interleaved: a burst of other jobs does not land on one configuration only
            for cores, workers, split in configs:
                runs[(cores, workers, split)].append(busy.measure(
                    lambda: verify(path, cores, log=log, workers=workers, split_plant=split)))
    finally:
        busy.close()
    rows, reference, model = [], {}, {}
    for (cores, workers, split), measured in runs.items():
        seconds, _, _, _, report = min(measured, key=lambda r: r[0])
        cpu = min(r[1] for r in measured)
        counts = {k: (v.checked, v.divergent) for k, v in report.cores.items()}
        same = reference.setdefault(cores, (report.verdict, counts)) == (report.verdict, counts)
        rows.append({"cores": "+".join(cores), "processes": workers, "plant_split": split,
                     "seconds": round(seconds, 2), "speed": round(log.cell_seconds / seconds, 1),
                     "busiest_cpu_s": round(cpu, 2), "speed_free_cores": round(log.cell_seconds / cpu, 1),
                     "verdict": report.verdict, "same_as_serial": same})
        if split and workers > 1:  # from the tasks' CPU: what more free cores would give (a model)
            _, _, tasks, here, _ = min(measured, key=lambda r: r[1])
            model["+".join(cores)] = {n: round(log.cell_seconds / (here + _makespan(tasks, n)), 1) for n in (2, 4, 8)}
    return {"log": path, "episodes": len(log.starts), "cell_seconds": round(log.cell_seconds, 1), "rows": rows,
            "modelled_speed_on_free_cores": model}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--log", help="a 5-episode session log (default: record one)")
    p.add_argument("--logs", type=int, default=100, help="logs in the folders (default 100)")
    p.add_argument("--jobs", type=int, default=2, help="local processes and Ray CPUs (default 2)")
    p.add_argument("--repeat", type=int, default=2, help="runs of the catalog and the one-log figures; the best counts")
    p.add_argument("--skip-ray", action="store_true")
    p.add_argument("--only", choices=("catalog", "verify-dir", "one-log"), action="append",
                   help="measure only this part (repeatable; default: all three)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    temp = Path(tempfile.mkdtemp(prefix="bench_fleet_"))
    try:
        path = args.log
        if path is None:
            path = str(temp / "five.mcap")
            print(f"recording {path} (five ground-truth pick_place episodes)...", file=sys.stderr)
            run_session(SessionConfig(spec=CellSpec(task="pick_place"), episodes=5, record=path, ground_truth=True),
                        progress=lambda _: None)
        parts = set(args.only or ("catalog", "verify-dir", "one-log"))
        goldens = _copies(sorted(DATASETS.glob("*.mcap")), args.logs, temp / "goldens")
        report = {"cpus": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()],
                  "catalog": {}, "verify_dir": {}, "one_log": None}
        if "catalog" in parts:
            report["catalog"]["goldens"] = bench_catalog(temp / "goldens", args.repeat)
            _copies([Path(path)], args.logs, temp / "sessions")
            report["catalog"]["five_episode_logs"] = bench_catalog(temp / "sessions", args.repeat)
            shutil.rmtree(temp / "sessions")
        if "verify-dir" in parts:
            print("verifying the golden copies...", file=sys.stderr)
            report["verify_dir"] = bench_verify_dir(goldens, args.jobs, not args.skip_ray)
        if "one-log" in parts:
            print("verifying the 5-episode log...", file=sys.stderr)
            report["one_log"] = bench_one_log(path, args.jobs, args.repeat, temp)
        report["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    finally:
        shutil.rmtree(temp, ignore_errors=True)
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{report['cpus']} CPUs, load average {report['load_average']} before, {report['load_average_after']} after")
    if report["catalog"]:
        print(f"\n{'datasets list':<34}{'logs':>5}{'MB':>8}{'scanner s':>11}{'summary s':>11}{'faster':>8}  same rows")
    for name, c in report["catalog"].items():
        print(f"  {name:<32}{c['logs']:>5}{c['mb']:>8.1f}{c['scan_s']:>11.3f}{c['summary_s']:>11.3f}"
              f"{c['faster']:>7.1f}×  {c['same_rows']}")
    if report["verify_dir"]:
        print(f"\n{'verify DIR (' + str(args.logs) + ' golden copies)':<34}{'s':>8}{'logs/s':>9}  identical")
    for name, v in report["verify_dir"].items():
        label = f"{v['processes']} local processes" if name == "local" else f"Ray head, {v['cpus']} CPUs"
        extra = (f"  (head started in {v['head_start_s']} s)" if name == "ray" else
                 f"  ({v['cpu_s_per_log']:.2f} CPU s a log: {v['logs_per_s_free_cores']} logs/s on free cores)")
        print(f"  {label:<32}{v['seconds']:>8.1f}{v['logs_per_s']:>9.2f}  {v['identical']}/{args.logs}{extra}")
    one = report["one_log"]
    if one is None:
        return 0
    print(f"\nverify one log: {one['episodes']} episodes, {one['cell_seconds']} s of cell time ({one['log']})")
    print(f"  {'cores':<22}{'processes':>10}{'plant split':>13}{'s':>8}{'× real time':>13}{'busiest CPU s':>15}"
          f"{'× on free cores':>17}  verdict, same as serial")
    for r in one["rows"]:
        print(f"  {r['cores']:<22}{r['processes']:>10}{str(r['plant_split']):>13}{r['seconds']:>8.2f}{r['speed']:>12.1f}×"
              f"{r['busiest_cpu_s']:>15.2f}{r['speed_free_cores']:>16.1f}×  {r['verdict']}, {r['same_as_serial']}")
    print("  modelled from each task's CPU seconds (the split run), × real time on N free cores:")
    for cores, speeds in one["modelled_speed_on_free_cores"].items():
        print(f"    {cores:<20}" + "  ".join(f"{n}: {v:.1f}×" for n, v in speeds.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
