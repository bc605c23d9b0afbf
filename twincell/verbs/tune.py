"""``twincell tune``: Bayesian optimisation of D_T, D_F and D_S (paper §3.5, §4.2.1).

Examples::

    twincell tune --tasks all --trials 20 --steps-per-trial 300000 --storage runs/tune.journal
    twincell tune --tasks all --steps-per-trial 150000 --short-steps 40000 --json     # multi-fidelity
    twincell tune --tasks pick_place cube_push --range D_T=0.2:0.4 --weights -1 0.5 5
    twincell tune --storage runs/tune.journal                 # killed? the same command resumes it
    twincell tune --replay runs/tune.journal --trial 9 --json  # re-train, re-evaluate, compare
    twincell tune --show runs/tune.journal --report runs/tune_report    # a stored study: table, plots
    twincell tune --ray 127.0.0.1:6379 --cpus-per-trial 1 --storage runs/tune_ray.journal
    twincell tune --worlds runs/recorded/ --held-out 0.25 --storage runs/worlds.journal --report runs/worlds
    twincell tune --worlds runs/recorded/ --where task=pick_place --ray 127.0.0.1:6379   # episodes on Ray
    twincell tune --worlds runs/recorded/ --range task_zone=0:0.3 --held-out 0.2   # the zone's radius as well

The study lives in an append-only Optuna journal file (``--storage``); running the same command again
resumes it, and a file that holds a study with other options is refused. ``--json`` prints
``{"trials": [{"number", "params": {"D_T", "D_F", "D_S"}, "value", "metrics", ...}, ...], "best": {...}}``.
"""

from __future__ import annotations

import argparse
import json

from twincell.spec import TASK_NAMES
from twincell.verbs.options import add_cell_options, positive

HELP = "tune D_T, D_F, D_S (and the task zone) by Bayesian optimisation (GP + log-EI)"


def _config(args: argparse.Namespace):
    from learn.tune import SearchSpace, TuneConfig, Weights
    from twincell.errors import ConfigError, UnknownNameError

    tasks = list(TASK_NAMES) if args.tasks == ["all"] else args.tasks
    for t in tasks:
        if t not in TASK_NAMES:
            raise UnknownNameError("task", t, (*TASK_NAMES, "all"))
    if args.trials < 1:
        raise ConfigError(f"--trials must be at least 1, got {args.trials}")
    worlds, extra = (), {}
    if args.worlds:
        worlds, tasks, extra = _recorded_worlds(args)
    elif args.where or args.held_out or args.compare or args.policy:
        raise ConfigError("--where, --held-out, --compare and --policy go with --worlds DIR")
    return TuneConfig(tasks=tuple(tasks), space=SearchSpace.parse(args.range or []),
                      weights=Weights.parse(args.weights) if args.weights else Weights(), trials=args.trials,
                      steps=args.steps_per_trial, short_steps=args.short_steps, eta=args.eta, episodes=args.episodes,
                      seed=args.seed, obstacle=args.obstacle, motion=args.motion, worlds=tuple(worlds), **extra)


def _recorded_worlds(args: argparse.Namespace):
    """The study's recorded worlds (those that can be rebuilt, prepared in this process), their tasks, and the
    held-out ones (kept on ``args`` for after the study)."""
    import sys

    from learn.tune_worlds import _WORLDS, prepare, select_worlds, split_held_out

    study, held = split_held_out(select_worlds(args.worlds, args.where or []), args.held_out)
    kept, problems = prepare(study, args.policy)
    for line in problems:
        print(f"twincell tune: {line}; left out", file=sys.stderr)
    if not kept:
        from twincell.errors import ConfigError

        raise ConfigError(f"--worlds {args.worlds}: none of the {len(study)} episodes' worlds can be rebuilt")
    args.held_out_worlds = held
    tasks = sorted({_WORLDS[r][0].task for r in kept})
    return kept, tasks, {"policy": args.policy}


def _compare_candidates(args: argparse.Namespace, best: dict | None, zoned: bool = False) -> dict[str, dict]:
    from learn.tune_worlds import PAPER_PARAMS
    from twincell.errors import ConfigError

    out = {}
    if best:
        out["recorded worlds (this study's best)"] = dict(best["params"])
    for text in args.compare or []:
        name, _, values = text.partition("=")
        try:
            numbers = [float(v) for v in values.split(",")]
        except ValueError:
            numbers = []
        if len(numbers) not in (3, 4):
            raise ConfigError(f"--compare takes NAME=D_T,D_F,D_S[,TASK_ZONE] (three numbers, and the zone's radius "
                              f"where it is not the logs' own), got {text!r}")
        out[name] = dict(zip(("D_T", "D_F", "D_S", "task_zone"), numbers))
    # The paper has no task zone: in a study that tunes the zone, its row runs the paper's switch (radius 0).
    out["paper (§4.2.1)"] = {**PAPER_PARAMS, **({"task_zone": 0.0} if zoned else {})}
    return out


def _params_text(p: dict) -> str:
    zone = f"  zone {p['task_zone']:.3f}" if "task_zone" in p else ""
    return f"D_T {p['D_T']:.3f}  D_F {p['D_F']:.3f}  D_S {p['D_S']:.4f}{zone}"


def _print_record(record: dict) -> None:
    from tqdm import tqdm  # its write keeps the progress bars below the lines

    if "error" in record:
        tqdm.write(f"iteration {record['iteration']:>3}  failed: {record['error']}")
        return
    p, m = record["params"], record["metrics"]
    tqdm.write(f"iteration {record['iteration']:>3}  {_params_text(p)}  "
          f"{record['fidelity']:<5}  success {m['success_rate']:6.1%}  overtime {m['overtime_rate']:5.1%}  "
          f"collision {m['collision_rate']:5.1%}  Y_BO {record['value']:+.4f}")


def _print_summary(summary: dict) -> None:
    for name, row in (summary.get("held_out") or {}).items():
        p = row["params"]
        print(f"held out ({row['episodes']} episodes), {name}: {_params_text(p)}  success {row['success_rate']:.1%}  overtime {row['overtime_rate']:.1%}  collision "
              f"{row['collision_rate']:.1%}  Y_BO {row['value']:+.4f}")
    best = summary["best"]
    print(f"{summary['evaluations']} evaluations, converged: {summary['converged']}, "
          f"{summary['train_steps']:,} training cell steps")
    if best:
        p, m = best["params"], best["metrics"]
        print(f"best: iteration {best['number']}  {_params_text(p)}  "
              f"success {m['success_rate']:.1%}  overtime {m['overtime_rate']:.1%}  collision "
              f"{m['collision_rate']:.1%}  Y_BO {best['value']:+.4f}")


def run(args: argparse.Namespace) -> int:
    from learn.tune import replay_trial, tune
    from twincell.errors import ConfigError

    if args.replay:
        if args.trial is None:
            raise ConfigError("--replay STUDY needs --trial K (the iteration to re-run)")
        from learn.tune import config_of_study

        stored = config_of_study(args.replay)
        trial_fn = None
        if stored.worlds:  # a study on recorded worlds re-runs them, it trains nothing
            from functools import partial

            from learn.tune_worlds import evaluate_on_worlds, prepare

            prepare(stored.worlds, stored.policy)
            trial_fn = partial(evaluate_on_worlds, jobs=args.jobs, ray_address=args.ray)
        result = replay_trial(args.replay, args.trial, **({"trial_fn": trial_fn} if trial_fn else {}))
        if args.json:
            print(json.dumps(result))
        else:
            verdict = "matches the log" if result["match"] else f"differs: {result['differences']}"
            print(f"iteration {args.trial}: logged Y_BO {result['logged_value']:+.6f}, replayed "
                  f"{result['replayed_value']:+.6f}; {verdict}")
        return 0 if result["match"] else 1
    if args.trial is not None:
        raise ConfigError("--trial K goes with --replay STUDY")
    if args.show:
        from learn.tune import load_summary

        summary = load_summary(args.show)
        if not args.json:
            for row in summary["trials"]:
                _print_record({**row, "iteration": row["number"]} if row["value"] is not None
                              else {"iteration": row["number"], "error": row.get("error", "failed")})
        _finish(args, summary)
        return 0
    config = _config(args)
    progress = None if args.json else _print_record
    if config.worlds:
        from functools import partial

        from learn.tune_worlds import compare_on_worlds, evaluate_on_worlds, prepare

        trial_fn = partial(evaluate_on_worlds, jobs=args.jobs, ray_address=args.ray)  # --ray: a trial's episodes
        summary = tune(config, args.storage, trial_fn=trial_fn, progress=progress, bars=not args.json)
        if args.held_out_worlds:
            held, problems = prepare(args.held_out_worlds, config.policy)
            summary["held_out"] = compare_on_worlds(held, _compare_candidates(args, summary["best"], config.space.task_zone is not None),
                                                    config.task_zone or None, config.policy, args.jobs, args.ray,
                                                    progress=not args.json)
            from learn.tune import y_bo

            for row in summary["held_out"].values():
                row["value"] = y_bo(row, config.weights)
            summary["held_out_problems"] = problems
    elif args.ray:
        from learn.tune_ray import tune_ray

        summary = tune_ray(config, args.ray, args.storage, cpus_per_trial=args.cpus_per_trial)
    else:
        summary = tune(config, args.storage, progress=progress, bars=not args.json)
    _finish(args, summary)
    return 0


def _finish(args: argparse.Namespace, summary: dict) -> None:
    if args.report:
        from learn.tune_report import write_report

        write_report(summary, args.report)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("tune", help=HELP,
                       description=__doc__.split("\n")[0], epilog=__doc__.split("Examples::")[1],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["all"], metavar="TASK",
                   help=f"'all' or some of {', '.join(TASK_NAMES)} (Y_BO is averaged over them)")
    p.add_argument("--trials", type=int, default=20, help="at most this many iterations (default 20)")
    p.add_argument("--steps-per-trial", type=int, default=300_000,
                   help="cell steps of training per task of a fully trained trial (default 300,000)")
    p.add_argument("--short-steps", type=int, default=None,
                   help="multi-fidelity: train every trial this long first; only promising ones go on")
    p.add_argument("--eta", type=int, default=3, help="successive halving: promote the best 1/eta (default 3)")
    p.add_argument("--episodes", type=positive, default=200, help="evaluation episodes per task (default 200)")
    p.add_argument("--seed", type=int, default=0, help="study seed: initial design, proposals, training seeds")
    p.add_argument("--storage", default="runs/tune.journal", help="the study's journal file (resumed if it exists)")
    p.add_argument("--range", action="append", metavar="NAME=LOW:HIGH",
                   help="override a search range, e.g. D_T=0.1:0.4 (repeatable); task_zone=0:0.3 tunes the task "
                        "zone's radius too (planning.adaptive; 0 is the paper's switch)")
    p.add_argument("--weights", nargs=3, metavar=("W_SUCCESS", "W_OVERTIME", "W_COLLIDE"),
                   help="ω of Y_BO (default -1 0.5 5)")
    add_cell_options(p, seed=False)
    p.add_argument("--worlds", metavar="DIR",
                   help="tune on recorded worlds: re-run every finished episode of the logs in DIR (or one log) in its "
                        "logged world with the shipped policies, no training (learn/tune_worlds.py)")
    p.add_argument("--where", action="append", default=[], metavar="FIELD=VALUE",
                   help="with --worlds: only the episodes that match, as in `datasets list` (repeatable)")
    p.add_argument("--held-out", type=float, default=0.0, metavar="FRACTION",
                   help="with --worlds: keep this share of the episodes out of the study, then compare the best, the "
                        "paper's and --compare's parameters on them")
    p.add_argument("--compare", action="append", default=[], metavar="NAME=D_T,D_F,D_S[,ZONE]",
                   help="with --held-out: another parameter set to compare (e.g. a training study's best)")
    p.add_argument("--policy", metavar="FILE", help="with --worlds and one task: this policy instead of the shipped one")
    p.add_argument("--jobs", type=int, default=None,
                   help="with --worlds: local processes a trial's episodes run in (default: the CPUs)")
    p.add_argument("--ray", metavar="ADDRESS", help="run trials in parallel on the Ray cluster at ADDRESS (with "
                                                    "--worlds: a trial's episodes)")
    p.add_argument("--cpus-per-trial", type=float, default=1, help="CPUs each Ray trial declares (default 1)")
    p.add_argument("--replay", metavar="STUDY", help="re-run one logged iteration of STUDY (with --trial)")
    p.add_argument("--trial", type=int, help="the iteration to re-run with --replay")
    p.add_argument("--show", metavar="STUDY", help="print a stored study (and --report it) without running")
    p.add_argument("--report", metavar="DIR", help="write the Fig. 8 plots and summary.md here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p
