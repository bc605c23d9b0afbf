"""Benchmark the BO tuner: one study over the five tasks, then the best parameters' policies measured on
fresh episodes (not the ones the study selected on) in the kinematic cell and in the SAPIEN twin.

Usage::

    nice -n 10 python bench/bench_tune.py --storage runs/tune_bench.journal --json runs/tune_bench.json
    python bench/bench_tune.py --storage runs/tune_bench.journal --skip-twin      # resume, kinematic only

Defaults are the study the report in docs/tuning.md used: multi-fidelity, 40,000 cell steps per task
for every trial, promoted trials continued to 150,000; 200 kinematic evaluation episodes per task;
at most 14 iterations. It resumes from ``--storage`` if killed. One process, one torch thread.
Goals (issue 7): best-so-far within 5 % of the final best in ≤ 12 evaluations; total env steps ≤ 20 %
of the paper's 17 × 5,000,000; final success, overtime and collision better than 98.2 %, 1.0 %, 0.8 %.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

PAPER_STEPS = 17 * 5_000_000
PAPER = {"success_rate": 0.982, "overtime_rate": 0.010, "collision_rate": 0.008}


def main() -> None:
    import torch

    from learn.envs import EnvConfig
    from learn.evaluate import evaluate, evaluate_kinematic
    from twincell.spec import CellSpec, PlannerParams
    from learn.tune import TASKS, TuneConfig, mean_metrics, tune
    from learn.tune_report import write_report

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--storage", default="runs/tune_bench.journal")
    parser.add_argument("--json", dest="json_out", default="runs/tune_bench.json")
    parser.add_argument("--trials", type=int, default=14)
    parser.add_argument("--steps", type=int, default=150_000)
    parser.add_argument("--short-steps", type=int, default=40_000)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--final-seed", type=int, default=1, help="evaluation seed of the final measurement")
    parser.add_argument("--skip-twin", action="store_true")
    parser.add_argument("--report", default="runs/tune_bench_report", help="folder for the plots and summary")
    args = parser.parse_args()
    torch.set_num_threads(1)

    config = TuneConfig(tasks=TASKS, trials=args.trials, steps=args.steps, short_steps=args.short_steps,
                        episodes=args.episodes)
    start = time.perf_counter()

    def progress(record: dict) -> None:
        if "error" in record:
            print(f"[{time.perf_counter() - start:7.0f} s] iteration {record['iteration']} FAILED {record['error']}",
                  flush=True)
            return
        m = record["metrics"]
        print(f"[{time.perf_counter() - start:7.0f} s] iteration {record['iteration']} {record['fidelity']:5} "
              f"{ {k: round(v, 4) for k, v in record['params'].items()} } Y_BO {record['value']:.4f} success "
              f"{m['success_rate']:.3f} overtime {m['overtime_rate']:.3f} collision {m['collision_rate']:.3f} "
              f"train steps {record['train_steps']:,}", flush=True)

    summary = tune(config, args.storage, progress=progress)
    study_wall = time.perf_counter() - start
    best = summary["best"]
    policies = {t: str(Path(args.storage + ".trials") / f"iter_{best['number']:03d}" / "full" / t / "policy.policy")
                for t in TASKS}
    final = {"params": best["params"], "iteration": best["number"], "kinematic": {}, "twin": {}}
    for task in TASKS:
        env = EnvConfig(spec=CellSpec(task=task), planner=PlannerParams(
            d_t=best["params"]["D_T"], d_f=best["params"]["D_F"], d_s=best["params"]["D_S"], task_zone=config.task_zone))
        final["kinematic"][task] = evaluate_kinematic(policies[task], env, episodes=args.episodes,
                                                      seed=args.final_seed)
    final["kinematic_mean"] = mean_metrics(final["kinematic"])
    print("final, kinematic, fresh episodes:", final["kinematic_mean"], flush=True)
    twin_start = time.perf_counter()
    if not args.skip_twin:
        for task in TASKS:
            env = EnvConfig(spec=CellSpec(task=task), planner=PlannerParams(
                d_t=best["params"]["D_T"], d_f=best["params"]["D_F"], d_s=best["params"]["D_S"], task_zone=config.task_zone))
            final["twin"][task] = evaluate(policies[task], env, episodes=args.episodes, seed=args.final_seed,
                                           workers=1, progress=False)
            print(f"twin {task}: {final['twin'][task]}", flush=True)
        final["twin_mean"] = mean_metrics(final["twin"])
        print("final, twin, fresh episodes:", final["twin_mean"], flush=True)
    out = {
        "command": "nice -n 10 python bench/bench_tune.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in [("storage", args.storage), ("trials", args.trials),
                                                       ("steps", args.steps), ("short_steps", args.short_steps),
                                                       ("episodes", args.episodes)]),
        "evaluations": summary["evaluations"], "converged": summary["converged"],
        "evaluations_to_within_5pct": summary["evaluations_to_within_5pct"],
        "train_steps": summary["train_steps"], "eval_steps": summary["eval_steps"],
        "train_steps_fraction_of_paper": summary["train_steps"] / PAPER_STEPS,
        "study_wall_s": round(study_wall, 1), "twin_eval_wall_s": round(time.perf_counter() - twin_start, 1),
        "best": best, "final": final, "paper": PAPER, "summary": summary,
    }
    Path(args.json_out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json_out).write_text(json.dumps(out, indent=2))
    write_report(summary, args.report, final=final)
    print(json.dumps({k: out[k] for k in ("evaluations", "converged", "evaluations_to_within_5pct", "train_steps",
                                          "eval_steps", "train_steps_fraction_of_paper", "study_wall_s")}))


if __name__ == "__main__":
    main()
