"""``twincell train``: train a policy with stable-baselines3 in the kinematic cell or the SAPIEN twin.

    twincell train --task pick_place --steps 300000 -o runs/pp
    twincell train --task drawer_open --backend twin --init runs/do/policy.policy --steps 50000 -o runs/do_twin
"""

from __future__ import annotations

import argparse
import json
import sys

from learn.fidelity import add_fidelity_options, fidelity_from
from twincell.verbs.options import add_cell_options, add_planner_options, add_task_option, cell_spec, planner_params

HELP = "train a policy with stable-baselines3 (PPO with the paper's settings, or SAC)"
ENV_MODES = ("adaptive", "pure")  # learn.envs.ENV_MODES (not imported: it loads the twin)


def add_env_options(p: argparse.ArgumentParser) -> None:
    """The environment's options, shared with ``eval``."""
    add_planner_options(p, modes=ENV_MODES)
    p.add_argument("--reward-factor", type=float, default=1.0, help="reward factor α (default 1)")
    p.add_argument("--step-cost", type=float, default=0.0,
                   help="not the paper's: a reward of -COST every cell step (default 0), against waiting where it is "
                        "safe (learn.reward)")
    p.add_argument("--action", choices=("step", "waypoint"), default="step",
                   help="step: the paper's action, a step of at most D_S; waypoint: a waypoint up to 10 cm away that "
                        "the straight-line planner reaches in up to 3 steps (Luijckers et al., the Improved PPO baseline)")
    add_cell_options(p)


def env_config(args: argparse.Namespace):
    """The ``EnvConfig`` of parsed environment options."""
    from learn.envs import EnvConfig
    from learn.reward import RewardConfig

    return EnvConfig(spec=cell_spec(args), planner=planner_params(args),
                     reward=RewardConfig(alpha=args.reward_factor, step_cost=args.step_cost), action=args.action)


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("train", help=HELP)
    add_task_option(p)
    p.add_argument("--algo", choices=("ppo", "sac", "sac-per"), default="ppo",
                   help="ppo (the paper's settings), sac, or sac-per: SAC with prioritized replay (Improved SAC)")
    p.add_argument("--steps", type=int, default=1_000_000, help="budget in cell steps (geometry steps count)")
    p.add_argument("--backend", choices=("kinematic", "twin"), default="kinematic",
                   help="kinematic: the vectorised state-based cell (fast); twin: the SAPIEN cell, one process per env")
    p.add_argument("--n-envs", type=int, default=0, help="parallel environments (default 64 kinematic, 2 twin)")
    p.add_argument("--shards", type=int, default=1,
                   help="kinematic backend: split the cells over this many processes (2 uses both cores)")
    add_fidelity_options(p, who="kinematic backend")
    p.add_argument("--init", help="policy file to start from (e.g. a kinematic pre-training, fine-tuned in the twin)")
    p.add_argument("--learning-rate", type=float, help="initial learning rate (default 3e-4; PPO's decays to 0)")
    p.add_argument("--ent-coef", type=float, help="entropy coefficient (default: PPO 0, SAC auto)")
    p.add_argument("--rollout", type=int, help="PPO: transitions per update over all environments (default 10240)")
    p.add_argument("-o", "--output", required=True, help="run folder")
    p.add_argument("--json", action="store_true")
    add_env_options(p)
    return p


def run(args: argparse.Namespace) -> int:
    from learn.train import TrainConfig, train

    config = TrainConfig(env=env_config(args), algo=args.algo, steps=args.steps, seed=args.seed,
                         backend=args.backend, n_envs=args.n_envs if args.n_envs else (64 if args.backend == "kinematic" else 2),
                         init=args.init, shards=args.shards, fidelity=fidelity_from(args),
                         learning_rate=args.learning_rate, ent_coef=args.ent_coef, rollout=args.rollout)
    summary = train(config, args.output, progress=not args.json, command="twincell " + " ".join(sys.argv[1:]))
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"trained {summary['algo']} ({summary['mode']}) for {summary['task']}: {summary['cell_steps']:,} cell steps, "
              f"{summary['wall_clock_s']:.0f} s\npolicy: {summary['policy']}\nlearning curve: {args.output}/learning_curve.png")
    return 0
