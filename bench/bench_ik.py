"""Benchmark the closed-form IK: batched poses/s and single-call ik_nearest latency.

Usage: ``python bench/bench_ik.py [--json] [--n N] [--repeat R]`` with the project root on sys.path
(installed editable, or ``PYTHONPATH=.``). BLAS threads are pinned to one so the number is per core.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

try:
    from planning import kinematics as K  # noqa: E402
    from planning import zu3  # noqa: E402
except ImportError as exc:  # pragma: no cover - only when run from the wrong place
    sys.exit(f"bench_ik: cannot import planning ({exc}); install the project (pip install -e .) or set PYTHONPATH=<repo root>")

GOAL_POSES_PER_S = 100_000


def _best_time(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(n: int, repeat: int, n_single: int) -> dict[str, float | int | bool]:
    rng = np.random.default_rng(0)
    q = rng.uniform(zu3.LOWER, zu3.UPPER, (n, 6))
    T = K.fk(q)
    q_cur = np.clip(q + rng.normal(0.0, 0.05, q.shape), zu3.LOWER, zu3.UPPER)

    t_batch = _best_time(lambda: K.ik_batch(T), repeat)
    t_nearest = _best_time(lambda: K.ik_nearest_batch(T, q_cur), repeat)

    qs, valid = K.ik_batch(T)
    Tf = K.fk(qs)
    pos_err = float(np.linalg.norm(Tf[..., :3, 3] - T[:, None, :3, 3], axis=-1)[valid].max())

    lat = []
    for i in range(n_single):
        t0 = time.perf_counter()
        K.ik_nearest(T[i], q_cur[i])
        lat.append(time.perf_counter() - t0)
    lat_us = np.array(lat) * 1e6
    t_fk = _best_time(lambda: K.fk(q), repeat)

    return {
        "n_poses": n,
        "ik_batch_poses_per_s": n / t_batch,
        "ik_nearest_batch_poses_per_s": n / t_nearest,
        "fk_poses_per_s": n / t_fk,
        "ik_nearest_single_median_us": float(np.median(lat_us)),
        "ik_nearest_single_p99_us": float(np.percentile(lat_us, 99)),
        "max_round_trip_pos_err_m": pos_err,
        "meets_goal": n / t_batch >= GOAL_POSES_PER_S,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    ap.add_argument("--n", type=int, default=20_000, help="poses per batched call (default 20000)")
    ap.add_argument("--repeat", type=int, default=5, help="timing repeats, best is reported (default 5)")
    ap.add_argument("--single", type=int, default=2000, help="single ik_nearest calls to time (default 2000)")
    args = ap.parse_args(argv)
    if args.n < 1 or args.repeat < 1 or not 1 <= args.single <= args.n:
        ap.error("need n >= 1, repeat >= 1 and 1 <= single <= n")
    r = run(args.n, args.repeat, args.single)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"ik_batch          {r['ik_batch_poses_per_s']:>12,.0f} poses/s  (goal {GOAL_POSES_PER_S:,}, 8 branches each)")
        print(f"ik_nearest_batch  {r['ik_nearest_batch_poses_per_s']:>12,.0f} poses/s")
        print(f"fk                {r['fk_poses_per_s']:>12,.0f} poses/s")
        print(
            f"ik_nearest single {r['ik_nearest_single_median_us']:>12.1f} us median, "
            f"{r['ik_nearest_single_p99_us']:.1f} us p99"
        )
        print(f"round-trip error  {r['max_round_trip_pos_err_m']:>12.2e} m (max over valid branches)")
    return 0 if r["meets_goal"] else 1


if __name__ == "__main__":
    sys.exit(main())
