"""``twincell eval``: a policy in the SAPIEN twin, with the paper's metrics (Table 2).

    twincell eval --task pick_place --episodes 200 --json
    twincell eval --task button_press --motion 3d --policy P --kinematic --speed-limit   # the training cell
"""

from __future__ import annotations

import argparse
import json

from learn.fidelity import add_fidelity_options, fidelity_from
from twincell.verbs.options import add_task_option, positive
from twincell.verbs.train import add_env_options, env_config

HELP = "evaluate a policy in the SAPIEN twin with the paper's metrics (Table 2)"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("eval", help=HELP)
    add_task_option(p)
    p.add_argument("--policy", help="policy file (default: the shipped policy of the task)")
    p.add_argument("--episodes", type=positive, default=200)
    p.add_argument("--workers", type=positive, default=2, help="evaluation processes (default 2)")
    p.add_argument("--kinematic", action="store_true",
                   help="in the kinematic training cell instead (seconds, not minutes; with the links the collisions hit)")
    add_fidelity_options(p, who="with --kinematic")
    p.add_argument("--json", action="store_true")
    add_env_options(p)
    return p


def run(args: argparse.Namespace) -> int:
    from learn.evaluate import evaluate, evaluate_kinematic
    from learn.shipped import shipped_policy
    from twincell.errors import ConfigError

    policy = args.policy or shipped_policy(args.task)
    fidelity = fidelity_from(args)
    if fidelity.header() and not args.kinematic:
        raise ConfigError(f"{' '.join(fidelity.flags())}: the kinematic cell's fidelity to the twin; add --kinematic, "
                          "or leave them out to evaluate in the twin")
    if args.kinematic:
        result = evaluate_kinematic(policy, env_config(args), episodes=args.episodes, seed=args.seed,
                                    fidelity=fidelity)
    else:
        result = evaluate(policy, env_config(args), episodes=args.episodes, seed=args.seed,
                          workers=args.workers, progress=not args.json)
    if args.json:
        print(json.dumps(result))
        return 0
    steps = "-" if result["mean_steps"] is None else f"{result['mean_steps']:.1f} ± {result['steps_se'] or 0:.1f}"
    print(f"{'task':<14}{'episodes':>9}{'success':>17}{'mean steps':>16}{'collision':>11}{'overtime':>10}")
    print(f"{result['task']:<14}{result['episodes']:>9}{result['success_rate']:>9.1%} ± {result['success_se']:.1%}"
          f"{steps:>16}{result['collision_rate']:>11.1%}{result['overtime_rate']:>10.1%}")
    if result.get("collision_links"):
        print("collisions hit: " + ", ".join(f"{link} {n}" for link, n in result["collision_links"].items()))
    return 0
