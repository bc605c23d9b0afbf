"""``twincell verify``: re-run a log's cores on their logged inputs and compare every output byte for byte.

    twincell verify datasets/pick_place.mcap --json
    twincell verify run.mcap --cores planner --set D_T=0.2      # a divergence is expected
    twincell verify datasets/                                   # every log of a folder, on the local cores
    twincell verify runs/ --where task=pick_place --jobs 4      # a catalog query (`datasets list`'s filters)
    twincell verify runs/ --ray 10.0.0.5:6379 --json            # on a Ray cluster

Over a folder it prints one line per log and a summary, and exits 1 when any log diverged (or is damaged),
else 2 when any could not be verified (not a session log, not MCAP: its line says why), else 3 when any
is only equivalent (``--tolerance``), else 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from replay.changes import parse_changes
from replay.verify import EXIT_CODES, VerifyReport, batch_summary, batch_verdict, verify, verify_logs
from twincell.errors import ConfigError
from twincell.verbs.options import log_or_folder, positive

HELP = "re-run the cores on a log's inputs (or every log of a folder) and compare every output byte for byte"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("verify", help=HELP)
    p.add_argument("log", type=log_or_folder, help="a log, or a folder of logs (its .mcap files)")
    p.add_argument("--cores", default="perception,twin,planner,plant",
                   help="which cores to re-run, comma-separated (default: all; perception needs the images)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="re-run with a changed planner parameter (D_T, D_S, task_zone) or policy: a divergence is "
                        "expected")
    p.add_argument("--workers", type=int, default=None,
                   help="one log: processes to re-run its cores in, the plant's episodes split over them (default: "
                        "the CPUs; 1: all in this process, as under an emulator)")
    p.add_argument("--where", action="append", default=[], metavar="FIELD=VALUE",
                   help="a folder: only its logs with an episode that matches, as `datasets list --where` (repeatable)")
    p.add_argument("--jobs", type=positive, default=None,
                   help="a folder: logs verified at once, one process each (default: the CPUs)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="a folder: verify its logs on the Ray cluster at ADDRESS, one CPU each")
    p.add_argument("--tolerance", action="store_true",
                   help="for a machine that cannot give the same bits (another architecture): a message whose every "
                        "differing field is within replay/tolerance.py's table is equivalent. Exit 0 identical, "
                        "3 equivalent, 1 diverged")
    p.add_argument("--json", action="store_true")
    return p


def run(args: argparse.Namespace) -> int:
    cores = tuple(c.strip() for c in args.cores.split(",") if c.strip())
    changes = parse_changes(args.set)
    if Path(args.log).is_dir():
        return _run_folder(args, cores, changes)
    for flag, value in (("--where", args.where), ("--jobs", args.jobs), ("--ray", args.ray)):
        if value:
            raise ConfigError(f"{flag} is for a folder of logs; {args.log} is one log")
    report = verify(args.log, cores, changes, progress=not args.json, workers=args.workers,
                    tolerant=args.tolerance)
    for warning in report.warnings:
        print(f"twincell verify: {warning}", file=sys.stderr)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(_summary(report))
    return EXIT_CODES.get(report.verdict, 1)


def _run_folder(args: argparse.Namespace, cores: tuple[str, ...], changes: dict) -> int:
    from replay.fleet import default_jobs, select_logs

    if args.workers is not None:
        raise ConfigError("--workers splits one log's re-run; over a folder each log runs in one process: "
                          "use --jobs for how many at once")
    paths = select_logs(args.log, args.where)
    if not paths:
        raise ConfigError(f"no logs in {args.log}" + (" match " + " and ".join(args.where) if args.where else ""))

    from tqdm import tqdm  # its write keeps the progress bar below the lines

    def line(i: int, result) -> None:
        if not args.json:
            tqdm.write(_log_line(result))

    began = time.perf_counter()
    results = verify_logs(paths, cores, changes, tolerant=args.tolerance, jobs=args.jobs, ray_address=args.ray,
                          progress=not args.json, on_result=line)
    summary = batch_summary(results, time.perf_counter() - began)
    summary.update(jobs=None if args.ray else min(args.jobs or default_jobs(), len(paths)), ray=args.ray)
    warnings = dict.fromkeys(w for r in results if r.ok for w in r.value.warnings)  # once each, in order
    for warning in warnings:
        print(f"twincell verify: {warning}", file=sys.stderr)
    if args.json:
        logs = [r.value.to_dict() if r.ok else {"log": r.path, "verdict": batch_verdict(r), "error": r.error}
                for r in results]
        print(json.dumps({"logs": logs, "summary": summary}))
    else:
        print(_batch_line(summary))
    return summary["exit"]


def _log_line(result) -> str:
    """One line for one log of a batch."""
    if not result.ok:
        error = result.error.removeprefix(f"{result.path}: ")
        return f"{result.path}: cannot verify: {error}" + (" (a bug: please report it)" if result.unexpected else "")
    report = result.value
    head = _summary(report).splitlines()[0]
    damage = [w.removeprefix(f"{report.log}: ") for w in report.warnings if w.startswith(f"{report.log}: damaged at byte")]
    return f"{head} ({damage[0]})" if damage else head


def _batch_line(s: dict) -> str:
    where = f"on Ray at {s['ray']}" if s["ray"] else f"{s['jobs']} process{'es' if s['jobs'] != 1 else ''}"
    parts = ", ".join(f"{s[v]} {v}" for v in ("identical", "equivalent", "diverged", "damaged", "empty", "unreadable",
                                               "failed") if s[v] or v in ("identical", "diverged"))
    rate = f", {s['logs_per_s']:.2f} logs/s" if s["logs_per_s"] else ""
    return f"{s['logs']} logs verified in {s['seconds']:.1f} s ({where}{rate}): {parts}"


def _summary(report: VerifyReport) -> str:
    lines = []
    for name, c in report.cores.items():
        state = (f"skipped: {c.skipped}" if c.skipped else f"{c.divergent} differ" if c.divergent
                 else f"{c.equivalent} within tolerance" if c.equivalent else "identical")
        lines.append(f"  {name:<11}{c.checked:>7} messages  {state}")
    speed = f", {report.log_seconds / report.seconds:.1f}× real time" if report.seconds > 0 and report.log_seconds else ""
    first = report.first_divergence
    equivalent = sum(c.equivalent for c in report.cores.values())
    largest = ", ".join(f"{k} {v:.2g}" for k, v in sorted(report.max_delta.items(), key=lambda kv: -kv[1])[:4])
    head = (f"identical: {report.messages_checked} messages re-run in {report.seconds:.1f} s{speed}" if report.identical
            else f"DIVERGED at {first}" if first
            else f"equivalent within tolerance: {equivalent} of {report.messages_checked} messages differ in their "
                 f"last bits (largest Δ: {largest})" if report.verdict == "equivalent"
            else "damaged: what could be read is identical, the rest was not verified" if report.damaged
            else "nothing to verify: the log holds no core outputs")
    return "\n".join([f"{report.log}: {head}", *lines])
