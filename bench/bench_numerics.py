"""Benchmark the numerics profile (twincell/numerics.py): does every log re-run to the same bits on every
CPU, and what does pinning the code paths cost?

Usage::

    python bench/bench_numerics.py matrix [--cpus native,SandyBridge,Haswell,EPYC] [--goldens all] [--jobs 2] [--json]
    python bench/bench_numerics.py ablate [--goldens halt_foreign,light_switch,pick_place] [--cpu native] [--json]
    python bench/bench_numerics.py cost [--json]

``matrix``: every golden episode verified (all cores, ``--workers 1``) natively and under qemu-user
emulating each CPU model, and ``whatif`` re-run on the collision golden, a closed loop where a
difference would compound: its outcome, steps and the digest of every message it made must be the
same on every CPU. Without AVX (Nehalem, Westmere) perception cannot load open3d: there the twin,
planner and plant are verified and what-if is skipped. Each run has a time limit; under qemu a verify
takes 30-60 s and the closed-loop what-if several minutes. Exits 1 if any cell of the matrix differs.

``ablate``: which of the profile's variables matter on a CPU: every golden verified with each one left
out in turn (the goldens were blessed under all of them).

``cost``: perception fps (bench_perception), the twin's, planner's and plant's ms a message and verify
× real time (bench_verify), and PPO training cell steps/s (a short kinematic run), each under the
profile and with it off (``TWINCELL_NUMERICS=off`` and none of its variables), on this machine.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from twincell import numerics  # noqa: E402

DATASETS = ROOT / "datasets"
#: Every model qemu 10's TCG runs here that differs in the instruction sets twincell's libraries dispatch
#: on (no AVX; AVX; AVX2+FMA; AMD's; AVX-512 models run with AVX-512 masked off by TCG).
CPUS = ("native", "Nehalem", "Westmere", "SandyBridge", "IvyBridge", "Haswell", "Broadwell", "Skylake-Client",
        "EPYC", "EPYC-Rome", "EPYC-Milan", "Dhyana")
NO_AVX = {"Nehalem", "Westmere"}
LIMIT_S = 1800


def _cmd(cpu: str, *args: str) -> list[str]:
    base = [sys.executable, "-m", "twincell.cli", *args]
    return base if cpu == "native" else [shutil.which("qemu-x86_64") or "qemu-x86_64", "-cpu", cpu, *base]


def _run_json(cmd: list[str], env: dict) -> tuple[dict | None, str, float]:
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=LIMIT_S, env=env, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {LIMIT_S} s", time.perf_counter() - t0
    lines = out.stdout.strip().splitlines()
    try:
        return json.loads(lines[-1]), out.stderr[-500:], time.perf_counter() - t0
    except (IndexError, json.JSONDecodeError):
        return None, f"exit {out.returncode}: {out.stderr[-500:]}", time.perf_counter() - t0


def _verify(cpu: str, golden: str) -> dict:
    cores = "twin,planner,plant" if cpu in NO_AVX else "perception,twin,planner,plant"
    report, err, secs = _run_json(_cmd(cpu, "verify", str(DATASETS / f"{golden}.mcap"), "--cores", cores,
                                       "--workers", "1", "--json"), numerics.profile_env())
    if report is None:
        return {"cpu": cpu, "golden": golden, "verdict": "error", "error": err, "seconds": round(secs, 1)}
    first = report.get("first_divergence")
    return {"cpu": cpu, "golden": golden, "verdict": "identical" if report["identical"] else "diverged",
            "cores": cores, "checked": report["messages_checked"], "seconds": round(secs, 1),
            "first_divergence": first}


def _whatif(cpu: str) -> dict:
    if cpu in NO_AVX:
        return {"cpu": cpu, "verdict": "skipped", "why": "perception needs AVX (open3d)"}
    report, err, secs = _run_json(_cmd(cpu, "whatif", str(DATASETS / "collision.mcap"), "--json"),
                                  numerics.profile_env())
    if report is None:
        return {"cpu": cpu, "verdict": "error", "error": err, "seconds": round(secs, 1)}
    ep = report["episodes"][0]["whatif"]
    return {"cpu": cpu, "outcome": ep["outcome"], "steps": ep["steps"], "digest": ep["digest"], "seconds": round(secs, 1)}


def matrix(cpus: list[str], goldens: list[str], jobs: int, whatif: bool, progress) -> dict:
    jobs_list = [(cpu, g) for cpu in cpus for g in goldens]
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(_verify, cpu, g) for cpu, g in jobs_list]
        wf = [pool.submit(_whatif, cpu) for cpu in cpus] if whatif else []
        rows = []
        for f in futures:
            rows.append(f.result())
            progress(rows[-1])
        what = [f.result() for f in wf]
    ran = [w for w in what if "digest" in w]
    digests = {w["digest"] for w in ran}
    ok = all(r["verdict"] == "identical" for r in rows) and len(digests) <= 1 and all(
        w.get("verdict") != "error" for w in what)
    return {"profile": numerics.PROFILE, "machine": numerics.machine()["cpu_model"], "verify": rows,
            "whatif": what, "whatif_same_bits": len(digests) <= 1, "all_identical": ok}


# -- ablation -------------------------------------------------------------------------------------
def ablate(goldens: list[str], cpu: str, progress) -> dict:
    """Which of the profile's variables matter here: each golden verified with one variable left out.
    The goldens were blessed under the whole profile, so a divergence names a variable whose absence
    changes this CPU's code path."""
    rows = []
    for var in [None, *(k for k in numerics.PROFILE_ENV if k != "TWINCELL_NUMERICS")]:
        env = numerics.profile_env()
        if var is not None:
            env.pop(var)
        env["TWINCELL_NUMERICS"] = "off"  # keep it from re-executing itself with the whole profile
        for golden in goldens:
            report, err, secs = _run_json(_cmd(cpu, "verify", str(DATASETS / f"{golden}.mcap"), "--workers", "1",
                                               "--json"), env)
            row = {"without": var or "(nothing)", "golden": golden, "seconds": round(secs, 1)}
            if report is None:
                row.update(verdict="error", error=err)
            else:
                row.update(verdict="identical" if report["identical"] else "diverged",
                           diverged={k: c["divergent"] for k, c in report["cores"].items() if c["divergent"]},
                           first=str((report.get("first_divergence") or {}).get("fields", ""))[:200])
            rows.append(row)
            progress(row)
    return {"cpu": cpu, "rows": rows}


# -- cost -----------------------------------------------------------------------------------------
def _profiles() -> dict[str, dict]:
    return {"profile": numerics.profile_env(), "off": {**numerics.plain_env(), "TWINCELL_NUMERICS": "off"}}


def cost(progress) -> dict:
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, env in _profiles().items():
            row: dict = {}
            perc, err, _ = _run_json([sys.executable, str(ROOT / "bench" / "bench_perception.py"), "--frames", "20",
                                      "--json"], env)
            row["perception_fps"] = perc.get("fps") if perc else err
            ver, err, _ = _run_json([sys.executable, str(ROOT / "bench" / "bench_verify.py"), "--json"], env)
            if ver:
                row["verify_x_real_time"] = {k: v["speed"] for k, v in ver["figures"].items()} if "figures" in ver else ver
                row["ms_per_message"] = {k: v["ms_per_message"] for k, v in ver.get("per_core", {}).items()}
            else:
                row["verify"] = err
            train, err, _ = _run_json([sys.executable, "-m", "twincell.cli", "train", "--task", "cube_push", "--backend",
                                       "kinematic", "--steps", "60000", "--seed", "0", "--task-zone", "0", "-o",
                                       f"{tmp}/{name}", "--json"], env)
            row["training_cell_steps_per_s"] = (round(train["cell_steps"] / train["wall_clock_s"]) if train else err)
            out[name] = row
            progress({name: row})
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    m = sub.add_parser("matrix")
    m.add_argument("--cpus", default=",".join(CPUS))
    m.add_argument("--goldens", default="all")
    m.add_argument("--jobs", type=int, default=2, help="runs at once (default 2: the cores)")
    m.add_argument("--no-whatif", action="store_true")
    m.add_argument("--json", action="store_true")
    a = sub.add_parser("ablate")
    a.add_argument("--goldens", default="halt_foreign,light_switch,pick_place")
    a.add_argument("--cpu", default="native")
    a.add_argument("--json", action="store_true")
    c = sub.add_parser("cost")
    c.add_argument("--json", action="store_true")
    args = p.parse_args()
    say = (lambda _: None) if args.json else (lambda row: print(json.dumps(row), file=sys.stderr, flush=True))
    if args.what == "matrix":
        goldens = (sorted(json.loads((DATASETS / "manifest.json").read_text())["episodes"]) if args.goldens == "all"
                   else args.goldens.split(","))
        result = matrix(args.cpus.split(","), goldens, args.jobs, not args.no_whatif, say)
        if args.json:
            print(json.dumps(result))
        else:
            _print_matrix(result, goldens, args.cpus.split(","))
        return 0 if result["all_identical"] else 1
    if args.what == "ablate":
        result = ablate(args.goldens.split(","), args.cpu, say)
        if args.json:
            print(json.dumps(result))
        else:
            for r in result["rows"]:
                print(f"without {r['without']:<26}{r['golden']:<14}{r['verdict']:<10}{r.get('diverged', '')} "
                      f"{r.get('first', r.get('error', ''))}")
        return 0
    result = cost(say)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


def _print_matrix(result: dict, goldens: list[str], cpus: list[str]) -> None:
    cells = {(r["cpu"], r["golden"]): r for r in result["verify"]}
    print(f"profile {result['profile']} on {result['machine']}: verify of each golden (all cores; twin, planner, "
          f"plant without AVX)")
    print(f"{'cpu':<16}" + "".join(f"{g[:13]:>14}" for g in goldens))
    for cpu in cpus:
        print(f"{cpu:<16}" + "".join(f"{cells[(cpu, g)]['verdict']:>14}" for g in goldens))
    if result["whatif"]:
        print("\nwhatif on the collision golden (closed loop):")
        for w in result["whatif"]:
            print(f"  {w['cpu']:<16}" + (f"{w['outcome']} @{w['steps']}  digest {w['digest'][:16]}  {w['seconds']} s"
                                          if "digest" in w else w.get("why") or w.get("error", "")))
        print(f"  same bits on every CPU: {result['whatif_same_bits']}")
    print(f"\nall identical: {result['all_identical']}")


if __name__ == "__main__":
    sys.exit(main())
