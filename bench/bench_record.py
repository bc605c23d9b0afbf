"""Benchmark sustained recording throughput, MB/s of message payload, on 640x480 RGB-D frame pairs.

Usage: ``python bench/bench_record.py [--pairs N] [--json] [--keep DIR]`` with the project root
importable (installed editable, or ``PYTHONPATH=.``). Goal (issue 5): ≥ 250 MB/s through the bus.

Frames: foxglove RawImage, colour rgb8 (921,600 bytes) and depth 32FC1 (1,228,800 bytes), a synthetic
scene (table gradient, a moving plate, a few boxes, sensor noise of a few counts / millimetres) so
that zstd sees data about as compressible as a render; 16 distinct pairs are cycled.

Three figures on the same frames, each from a settled disk (``settle``):
- ``mcap_writer``: mcap's own Writer in this process (zstd, its default 1 MiB chunks): the ceiling;
- ``log_writer``: capture.logfile.LogWriter in this process (what the recorder does, without the bus);
- ``bus``: a publisher process sends the pairs as fast as Zenoh's reliable, blocking transport takes
  them to a recorder process (``python -m capture.recorder``) writing zstd MCAP; MB/s is payload bytes
  over the recorder's time from its first to its last message, and the recorder's counts must show
  every pair received and zero lost (checked against the publisher's NodeStats).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

try:
    from capture.bus import Bus, BusConfig, free_port
    from capture.logfile import LogReader, LogWriter
    from capture.messages import NodeStats, RawImage, TopicCount
except ImportError as exc:  # pragma: no cover - only when run from the wrong place
    sys.exit(f"bench_record: cannot import the project ({exc}); pip install -e . or set PYTHONPATH=<repo root>")

GOAL_MB_S = 250.0
W, H = 640, 480
DISTINCT = 16


def make_frames(n: int = DISTINCT, seed: int = 0) -> list[tuple[bytes, bytes]]:
    """n (colour, depth) RawImage payload pairs of a synthetic cell view."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    out = []
    for i in range(n):
        color = np.empty((H, W, 3), np.float32)
        color[..., 0] = 120 + 40 * xx / W
        color[..., 1] = 110 + 30 * yy / H
        color[..., 2] = 90 + 20 * (xx + yy) / (W + H)
        depth = 0.9 + 0.4 * yy / H                       # the table, farther up the image
        x0 = 100 + 20 * i                                # the moving plate
        color[200:260, x0:x0 + 80] = (40, 160, 60)
        depth[200:260, x0:x0 + 80] -= 0.12
        for bx, by in ((400, 300), (500, 150)):          # two fixtures
            color[by:by + 50, bx:bx + 50] = (180, 40, 40)
            depth[by:by + 50, bx:bx + 50] -= 0.05
        color += rng.normal(0, 2.0, color.shape)
        depth += rng.normal(0, 0.002, depth.shape).astype(np.float32)
        c = RawImage(width=W, height=H, encoding="rgb8", step=W * 3, frame_id="camera",
                     data=np.clip(color, 0, 255).astype(np.uint8).tobytes())
        d = RawImage(width=W, height=H, encoding="32FC1", step=W * 4, frame_id="camera",
                     data=depth.astype(np.float32).tobytes())
        out.append((c.SerializeToString(), d.SerializeToString()))
    return out


def bench_mcap_writer(frames, pairs: int, path: Path) -> dict:
    from mcap.writer import CompressionType, Writer

    from capture.messages import schema_of

    name, fds = schema_of(RawImage)
    t0, c0 = time.perf_counter(), time.process_time()
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start()
        schema = w.register_schema(name, "protobuf", fds)
        ch = [w.register_channel(f"twincell/bench/camera/{t}", "protobuf", schema) for t in ("color", "depth")]
        nbytes = 0
        for i in range(pairs):
            c, d = frames[i % len(frames)]
            now = time.time_ns()
            w.add_message(ch[0], log_time=now, data=c, publish_time=now, sequence=i + 1)
            w.add_message(ch[1], log_time=now, data=d, publish_time=now, sequence=i + 1)
            nbytes += len(c) + len(d)
        w.finish()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"mb_per_s": nbytes / 1e6 / dt, "bytes": nbytes, "seconds": dt, "cpu_s": cpu,
            "mb_per_cpu_s": nbytes / 1e6 / cpu, "file_mb": path.stat().st_size / 1e6}


def bench_log_writer(frames, pairs: int, path: Path) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    nbytes = 0
    with LogWriter(path) as w:
        for i in range(pairs):
            c, d = frames[i % len(frames)]
            now = time.time_ns()
            w.write("twincell/bench/camera/color", c, sequence=i + 1, publish_ns=now, log_ns=now)
            w.write("twincell/bench/camera/depth", d, sequence=i + 1, publish_ns=now, log_ns=now)
            nbytes += len(c) + len(d)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"mb_per_s": nbytes / 1e6 / dt, "bytes": nbytes, "seconds": dt, "cpu_s": cpu,
            "mb_per_cpu_s": nbytes / 1e6 / cpu, "file_mb": path.stat().st_size / 1e6}


def run_publisher(port: int, pairs: int, cell: str) -> None:
    """The publisher process: wait for the recorder, send the pairs, then this node's NodeStats."""
    frames = make_frames()
    bus = Bus(BusConfig(cell=cell, listen=(), connect=(f"tcp/127.0.0.1:{port}",)), node="bench_camera")
    try:
        bus.announce()
        missing = bus.wait_for_nodes({"recorder"}, timeout=20)
        if missing:
            sys.exit("bench_record publisher: the recorder never appeared")
        color, depth = bus.publisher("camera/color"), bus.publisher("camera/depth")
        t0 = time.perf_counter()
        for i in range(pairs):
            c, d = frames[i % len(frames)]
            color.put(c)
            depth.put(d)
        dt = time.perf_counter() - t0
        stats = NodeStats(node="bench_camera")
        for key, c in bus.counts.items():
            stats.topics.append(TopicCount(topic=key, published=c.published))
        bus.publisher("stats/bench_camera").put(stats)
        print(json.dumps({"publish_s": dt}), flush=True)
        time.sleep(0.5)
    finally:
        bus.close()


def bench_bus(pairs: int, out: Path, cell: str = "bench") -> dict:
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1]) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    bus_json = json.dumps({"cell": cell, "listen": [f"tcp/127.0.0.1:{port}"]})
    def children_cpu() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    cpu0 = children_cpu()
    recorder = subprocess.Popen([sys.executable, "-m", "capture.recorder", "--bus", bus_json, "-o", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        ready = recorder.stderr.readline()
        if "ready" not in ready:
            raise SystemExit(f"bench_record: the recorder did not start: {ready}{recorder.stderr.read()}")
        pub = subprocess.run([sys.executable, __file__, "--publisher", str(port), "--pairs", str(pairs), "--cell", cell],
                             capture_output=True, text=True, env=env, timeout=600)
        if pub.returncode != 0:
            raise SystemExit(f"bench_record: the publisher failed: {pub.stderr[-2000:]}")
        publish_s = json.loads(pub.stdout.strip().splitlines()[-1])["publish_s"]
        cpu_publisher = children_cpu() - cpu0
        recorder.send_signal(signal.SIGTERM)
        stdout, stderr = recorder.communicate(timeout=120)
        cpu_recorder = children_cpu() - cpu0 - cpu_publisher
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    summary = json.loads(stdout.strip().splitlines()[-1])
    topics = summary["topics"]
    keys = [f"twincell/{cell}/camera/color", f"twincell/{cell}/camera/depth"]
    received = {k.rsplit("/", 1)[1]: topics.get(k, {}).get("received", 0) for k in keys}
    lost = sum(topics.get(k, {}).get("lost", 0) for k in keys)
    published = {k.rsplit("/", 1)[1]: topics.get(k, {}).get("published") for k in keys}
    in_log = sum(1 for _ in LogReader(out).messages(keys))
    ok = lost == 0 and all(v == pairs for v in received.values()) and all(v == pairs for v in published.values()) \
        and in_log == 2 * pairs
    return {"mb_per_s": summary["mb_per_s"], "bytes": summary["bytes"], "seconds": summary["duration_s"],
            "publish_s": publish_s, "received": received, "published": published, "lost": lost,
            "in_log": in_log, "complete": ok, "file_mb": out.stat().st_size / 1e6,
            # CPU seconds of each process over the whole run (start-up and frame making included)
            "cpu_recorder_s": cpu_recorder, "cpu_publisher_s": cpu_publisher,
            "mb_per_recorder_cpu_s": summary["bytes"] / 1e6 / cpu_recorder if cpu_recorder else None}


def settle(folder: Path, keep: bool) -> None:
    """Each measurement starts from the same state of the disk: the last one's log removed (unless kept)
    and everything written so far on disk. Otherwise a measurement pays for its predecessor's gigabytes
    of writeback, and the bus, measured last, came out at half its speed (about 200 against 390 MB/s)."""
    if not keep:
        for old in folder.glob("*.mcap"):
            old.unlink()
    os.sync()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=300, help="colour+depth pairs per measurement (default 300, 645 MB)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", help="folder to keep the logs in (default: a temporary folder, removed)")
    ap.add_argument("--only", choices=("mcap_writer", "log_writer", "bus"), action="append")
    ap.add_argument("--publisher", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--cell", default="bench", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.publisher:
        run_publisher(args.publisher, args.pairs, args.cell)
        return 0
    only = args.only or ["mcap_writer", "log_writer", "bus"]
    frames = make_frames()
    pair_mb = sum(len(x) for x in frames[0]) / 1e6
    with tempfile.TemporaryDirectory(prefix="bench_record_") as tmp:
        folder = Path(args.keep) if args.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        results = {}
        runs = {"mcap_writer": lambda out: bench_mcap_writer(frames, args.pairs, out),
                "log_writer": lambda out: bench_log_writer(frames, args.pairs, out),
                "bus": lambda out: bench_bus(args.pairs, out)}
        for name in [n for n in runs if n in only]:
            settle(folder, keep=bool(args.keep))
            results[name] = runs[name](folder / f"{name}.mcap")
    report = {"pairs": args.pairs, "pair_mb": pair_mb, "goal_mb_per_s": GOAL_MB_S, "cpus": os.cpu_count(),
              **{k: {n: round(v, 3) if isinstance(v, float) else v for n, v in r.items()} for k, r in results.items()}}
    if args.json:
        print(json.dumps(report))
        return 0 if results.get("bus", {}).get("complete", True) else 1
    print(f"recording {args.pairs} pairs of 640x480 rgb8 + 32FC1 RawImage ({pair_mb:.2f} MB a pair), zstd MCAP, "
          f"{os.cpu_count()} CPUs")
    for name, r in results.items():
        ratio = r["bytes"] / 1e6 / r["file_mb"] if r["file_mb"] else 0
        line = f"  {name:<12}{r['mb_per_s']:>8.1f} MB/s  ({r['bytes'] / 1e6:.0f} MB in {r['seconds']:.2f} s, file {r['file_mb']:.0f} MB, ratio {ratio:.2f})"
        if "mb_per_cpu_s" in r:
            line += f"\n  {'':<12}{r['mb_per_cpu_s']:>8.1f} MB per CPU second ({r['cpu_s']:.2f} CPU s)"
        if name == "bus":
            line += (f"\n  {'':<12}CPU: recorder {r['cpu_recorder_s']:.2f} s ({r['mb_per_recorder_cpu_s']:.0f} MB per CPU s), "
                     f"publisher {r['cpu_publisher_s']:.2f} s (whole processes, start-up included)")
            line += (f"\n  {'':<12}received {r['received']}, published {r['published']}, lost {r['lost']}, "
                     f"in log {r['in_log']}: {'complete' if r['complete'] else 'INCOMPLETE'}; "
                     f"goal {GOAL_MB_S:.0f} MB/s: {'met' if r['mb_per_s'] >= GOAL_MB_S else 'not met'}")
        print(line)
    return 0 if results.get("bus", {}).get("complete", True) else 1


if __name__ == "__main__":
    sys.exit(main())
