"""The ``twincell`` command: one verb per job.

Examples::

    twincell scripted --task all --episodes 100 --no-obstacle
    twincell scripted --task pick_place --episodes 50 --obstacle bar --motion 2d --json
    twincell snapshot --task drawer_open --seed 3 -o view.png      # also writes view_depth.png
    twincell urdf -o jaka_zu3.urdf
    twincell train --task pick_place --steps 300000 -o runs/pp
    twincell eval --task pick_place --episodes 200 --json
    twincell perceive --task all --motion 2d --frames 60 --json

Every error twincell raises on purpose becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from planning.adaptive import TASK_ZONE
from twincell.errors import TwincellError

TASK_NAMES = ("pick_place", "drawer_open", "light_switch", "button_press", "cube_push")
OBSTACLE_NAMES = ("plate", "plate-large", "bar")
MOTION_NAMES = ("1d", "2d", "3d")


def _choice(kind: str, valid: Sequence[str], allow_all: bool = False):
    """An argparse type whose error lists the valid names."""
    names = (*valid, "all") if allow_all else tuple(valid)

    def parse(value: str) -> str:
        if value not in names:
            raise argparse.ArgumentTypeError(f"unknown {kind} {value!r}; valid {kind}s: {', '.join(names)}")
        return value

    parse.__name__ = kind
    return parse


def _add_cell_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--obstacle", type=_choice("obstacle", OBSTACLE_NAMES), default="plate",
                   help="obstacle shape (default: plate, 10x10x0.3 cm)")
    p.add_argument("--motion", type=_choice("motion", MOTION_NAMES), default="1d", help="obstacle motion (default: 1d)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed+i)")


def cmd_scripted(args: argparse.Namespace) -> int:
    from learn.scripted_run import run_scripted_tasks

    tasks = list(TASK_NAMES) if args.task == "all" else [args.task]
    report = run_scripted_tasks(tasks, episodes=args.episodes, seed=args.seed,
                                obstacle=None if args.no_obstacle else args.obstacle, motion=args.motion,
                                step_size=args.step_size, progress=not args.json)
    if args.json:
        print(json.dumps(report))
    else:
        obstacle = "none" if args.no_obstacle else f"{args.obstacle} {args.motion}"
        print(f"geometry planner alone, obstacle: {obstacle}, {args.episodes} episodes per task, seeds {args.seed}..")
        print(f"{'task':<14}{'success':>9}{'collision':>11}{'overtime':>10}{'mean steps':>12}")
        for name, row in report["tasks"].items():
            steps = "-" if row["mean_steps"] is None else f"{row['mean_steps']:.1f}"
            print(f"{name:<14}{row['success_rate']:>9.1%}{row['collision_rate']:>11.1%}{row['overtime_rate']:>10.1%}{steps:>12}")
    return 0


def cmd_snapshot(args: argparse.Namespace) -> int:
    from twin.snapshot import save_snapshot

    color, depth = save_snapshot(args.output, task=args.task, obstacle=args.obstacle, motion=args.motion,
                                 seed=args.seed, width=args.width, height=args.height)
    print(f"colour: {color}\ndepth:  {depth}")
    return 0


def cmd_urdf(args: argparse.Namespace) -> int:
    from twin.robot import write_urdf

    print(write_urdf(args.output))
    return 0


def _env_config(args: argparse.Namespace, task: str):
    from learn.envs import EnvConfig
    from learn.reward import RewardConfig

    return EnvConfig(task=task, mode=args.mode, obstacle=args.obstacle, motion=args.motion, d_t=args.d_t,
                     d_s=args.d_s, task_zone=args.task_zone,
                     reward=RewardConfig(d_f=args.d_f, alpha=args.reward_factor))


def cmd_train(args: argparse.Namespace) -> int:
    from learn.train import TrainConfig, train

    config = TrainConfig(env=_env_config(args, args.task), algo=args.algo, steps=args.steps, seed=args.seed,
                         backend=args.backend, n_envs=args.n_envs if args.n_envs else (64 if args.backend == "kinematic" else 2),
                         init=args.init, shards=args.shards)
    summary = train(config, args.output, progress=not args.json, command="twincell " + " ".join(sys.argv[1:]))
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"trained {summary['algo']} ({summary['mode']}) for {summary['task']}: {summary['cell_steps']:,} cell steps, "
              f"{summary['wall_clock_s']:.0f} s\npolicy: {summary['policy']}\nlearning curve: {args.output}/learning_curve.png")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from learn.evaluate import evaluate
    from learn.shipped import shipped_policy

    policy = args.policy or shipped_policy(args.task)
    result = evaluate(policy, _env_config(args, args.task), episodes=args.episodes, seed=args.seed,
                      workers=args.workers, progress=not args.json)
    if args.json:
        print(json.dumps(result))
        return 0
    steps = "-" if result["mean_steps"] is None else f"{result['mean_steps']:.1f} ± {result['steps_se'] or 0:.1f}"
    print(f"{'task':<14}{'episodes':>9}{'success':>17}{'mean steps':>16}{'collision':>11}{'overtime':>10}")
    print(f"{result['task']:<14}{result['episodes']:>9}{result['success_rate']:>9.1%} ± {result['success_se']:.1%}"
          f"{steps:>16}{result['collision_rate']:>11.1%}{result['overtime_rate']:>10.1%}")
    return 0


def _add_planner_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", choices=("adaptive", "pure"), default="adaptive",
                   help="adaptive: geometry while D_ro > D_T (less in the task zone), the policy otherwise; pure: the "
                        "policy always")
    p.add_argument("--d-t", type=float, default=0.29, help="switch distance D_T, metres (default 0.29)")
    p.add_argument("--d-f", type=float, default=0.18, help="safety distance D_F of the reward, metres (default 0.18)")
    p.add_argument("--d-s", type=float, default=0.037, help="step size D_S (default 0.037)")
    p.add_argument("--task-zone", type=float, default=TASK_ZONE,
                   help=f"within this of the stage's grasp or goal, the switch distance is D_F (more for an obstacle "
                        f"closing in) instead of D_T, metres (default {TASK_ZONE}; 0: the paper's switch on D_T alone)")
    p.add_argument("--reward-factor", type=float, default=1.0, help="reward factor α (default 1)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="twincell", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = sub.add_parser("scripted", help="run the geometry planner alone and report success, collision, overtime")
    p.add_argument("--task", type=_choice("task", TASK_NAMES, allow_all=True), required=True)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--no-obstacle", action="store_true", help="take the obstacle out of the cell")
    p.add_argument("--step-size", type=float, default=0.037, help="D_S, metres per control step (default 0.037)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    _add_cell_options(p)
    p.set_defaults(func=cmd_scripted)

    p = sub.add_parser("snapshot", help="render the camera's colour and depth views of the cell to PNG")
    p.add_argument("--task", type=_choice("task", TASK_NAMES), default="pick_place")
    p.add_argument("-o", "--output", default="view.png")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    _add_cell_options(p)
    p.set_defaults(func=cmd_snapshot)

    p = sub.add_parser("train", help="train a policy with stable-baselines3 (PPO with the paper's settings, or SAC)")
    p.add_argument("--task", type=_choice("task", TASK_NAMES), required=True)
    p.add_argument("--algo", choices=("ppo", "sac"), default="ppo")
    p.add_argument("--steps", type=int, default=1_000_000, help="budget in cell steps (geometry steps count)")
    p.add_argument("--backend", choices=("kinematic", "twin"), default="kinematic",
                   help="kinematic: the vectorised state-based cell (fast); twin: the SAPIEN cell, one process per env")
    p.add_argument("--n-envs", type=int, default=0, help="parallel environments (default 64 kinematic, 2 twin)")
    p.add_argument("--shards", type=int, default=1,
                   help="kinematic backend: split the cells over this many processes (2 uses both cores)")
    p.add_argument("--init", help="policy file to start from (e.g. a kinematic pre-training, fine-tuned in the twin)")
    p.add_argument("-o", "--output", required=True, help="run folder")
    p.add_argument("--json", action="store_true")
    _add_planner_options(p)
    _add_cell_options(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a policy in the SAPIEN twin with the paper's metrics (Table 2)")
    p.add_argument("--task", type=_choice("task", TASK_NAMES), required=True)
    p.add_argument("--policy", help="policy file (default: the shipped policy of the task)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--workers", type=int, default=2, help="evaluation processes (default 2)")
    p.add_argument("--json", action="store_true")
    _add_planner_options(p)
    _add_cell_options(p)
    p.set_defaults(func=cmd_eval)

    from capture.perception.cli import add_perceive_parser

    add_perceive_parser(sub)

    from capture.record_cli import add_record_parsers
    from capture.session_cli import add_session_parsers
    from learn.tune_cli import add_tune_parser

    add_session_parsers(sub)
    add_record_parsers(sub)

    from replay.cli import add_replay_parsers

    add_replay_parsers(sub)

    add_tune_parser(sub)

    p = sub.add_parser("urdf", help="write the generated JAKA Zu3 + gripper URDF for viewers")
    p.add_argument("-o", "--output", default="jaka_zu3.urdf")
    p.set_defaults(func=cmd_urdf)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "episodes", 1) is not None and getattr(args, "episodes", 1) < 1:
        print("twincell: --episodes must be at least 1", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except TwincellError as exc:
        print(f"twincell {args.verb}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"twincell {args.verb}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The console script: start under the numerics profile (re-executing if need be), then run."""
    from twincell import numerics

    numerics.ensure()
    try:
        numerics.check_cpu()
    except numerics.UnsupportedCPU as exc:
        print(f"twincell: {exc}", file=sys.stderr)
        sys.exit(2)
    sys.exit(main())


if __name__ == "__main__":
    entry()
