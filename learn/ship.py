"""Re-create the shipped policies: for each task, pre-train adaptive PPO in the kinematic cell, fine-tune
it in the SAPIEN twin, evaluate 200 fresh-seed episodes in the twin, and write ``learn/policies/``
with its manifest (the exact commands, cell steps, wall-clock and evaluation of each).

    python -m learn.ship --tasks all            # about 10-15 minutes a task on 2 cores
    python -m learn.ship --tasks pick_place --kinematic-steps 300000 --twin-steps 100000
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from learn.policy import file_sha256
from learn.shipped import MANIFEST, POLICY_DIR, read_manifest
from twincell.spec import TASK_NAMES



def _run(cmd: list[str]) -> dict:
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"ship: `{' '.join(cmd)}` failed:\n{proc.stderr[-2000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["_wall"] = time.perf_counter() - start
    return out


def ship(task: str, runs: Path, kinematic_steps: int, twin_steps: int, episodes: int, seed: int) -> dict:
    twincell = [sys.executable, "-m", "twincell.cli"]
    # Trained on the paper's switch (the policy is asked whenever D_ro <= D_T, near the target too), as
    # the shipped files were; evaluated, like every session, with the task zone.
    pre = ["train", "--task", task, "--backend", "kinematic", "--steps", str(kinematic_steps), "--seed", str(seed),
           "--task-zone", "0", "-o", str(runs / f"{task}_kinematic"), "--json"]
    pre_summary = _run(twincell + pre)
    fine = ["train", "--task", task, "--backend", "twin", "--steps", str(twin_steps), "--seed", str(seed),
            "--task-zone", "0", "--init", str(runs / f"{task}_kinematic" / "policy.policy"), "-o", str(runs / task),
            "--json"]
    fine_summary = _run(twincell + fine) if twin_steps > 0 else None
    final = runs / task / "policy.policy" if fine_summary else runs / f"{task}_kinematic" / "policy.policy"
    POLICY_DIR.mkdir(parents=True, exist_ok=True)
    shipped = POLICY_DIR / f"{task}.policy"
    shutil.copyfile(final, shipped)
    evaluation = _run(twincell + ["eval", "--task", task, "--policy", str(shipped), "--episodes", str(episodes),
                                  "--json"])
    evaluation.pop("_wall")
    stages = [pre_summary] + ([fine_summary] if fine_summary else [])
    return {
        "file": shipped.name, "sha256": file_sha256(shipped),
        "commands": ["twincell " + " ".join(pre)] + (["twincell " + " ".join(fine)] if fine_summary else []),
        "command": f"python -m learn.ship --tasks {task} --kinematic-steps {kinematic_steps} --twin-steps {twin_steps}",
        "cell_steps": sum(s["cell_steps"] for s in stages),
        "cell_steps_by_stage": {"kinematic": pre_summary["cell_steps"],
                                "twin": fine_summary["cell_steps"] if fine_summary else 0},
        "wall_clock_s": round(sum(s["wall_clock_s"] for s in stages), 1),
        "env": pre_summary["env"], "evaluation": evaluation,
        "reproducible": reproducibility(twin_steps > 0),
    }


def reproducibility(twin_stage: bool) -> dict:
    """What a manifest entry says of re-running its commands on another machine (docs/determinism.md)."""
    from twincell import numerics

    out = {"numerics_profile": numerics.status()["profile"],
           "kinematic": "byte for byte on any x86-64 CPU with AVX under the profile (tried: natively on AMD EPYC "
                        "and under qemu-user Sandy Bridge and Haswell, --steps 4096)"}
    if twin_stage:
        out["twin"] = ("expected byte for byte under the profile (its physics re-simulates to the same bits on "
                       "every CPU tried), not tried under emulation: its environments run in worker processes, "
                       "which qemu-user runs natively")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["all"])
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--kinematic-steps", type=int, default=300_000)
    parser.add_argument("--twin-steps", type=int, default=100_000)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-only", action="store_true",
                        help="re-evaluate the shipped files (after a change to the twin or the controller)")
    args = parser.parse_args()
    tasks = TASK_NAMES if args.tasks == ["all"] else args.tasks
    manifest = read_manifest()
    for task in tasks:
        if args.eval_only:
            entry = manifest["policies"][task]
            evaluation = _run([sys.executable, "-m", "twincell.cli", "eval", "--task", task, "--policy",
                               str(POLICY_DIR / entry["file"]), "--episodes", str(args.episodes), "--json"])
            evaluation.pop("_wall")
            entry["evaluation"] = evaluation
            entry["reproducible"] = reproducibility(entry["cell_steps_by_stage"].get("twin", 0) > 0)
        else:
            entry = ship(task, Path(args.runs), args.kinematic_steps, args.twin_steps, args.episodes, args.seed)
        manifest.setdefault("policies", {})[task] = entry
        MANIFEST.write_text(json.dumps(manifest, indent=2) + "\n")
        ev = entry["evaluation"]
        print(f"{task}: success {ev['success_rate']:.1%}, collision {ev['collision_rate']:.1%}, overtime "
              f"{ev['overtime_rate']:.1%}, {entry['cell_steps']:,} cell steps, {entry['wall_clock_s']:.0f} s")


if __name__ == "__main__":
    from twincell import numerics

    numerics.ensure()  # trained and evaluated under the numerics profile: the same bytes on any x86-64 machine
    main()
