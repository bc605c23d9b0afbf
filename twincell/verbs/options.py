"""Options more than one verb takes, generated from the settings they fill (``twincell.spec``): a
name's choices, a default and its help come from the one place that defines them, and the parsed
options become a ``CellSpec`` or ``PlannerParams`` that checks them."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

from twincell.spec import (D_F, D_S, D_T, MAX_STEPS, MOTION_NAMES, OBSTACLE_NAMES, PLANNER_MODES, TASK_NAMES,
                           TASK_ZONE, ZONE_FLOOR, CellSpec, PlannerParams)

__all__ = ["choice", "positive", "non_negative", "positive_float", "log_file", "zenoh_config_file",
           "add_zenoh_config_option", "add_task_option", "add_cell_options", "add_planner_options", "cell_spec",
           "planner_params"]


def choice(kind: str, valid: Sequence[str], allow_all: bool = False):
    """An argparse type whose error lists the valid names."""
    names = (*valid, "all") if allow_all else tuple(valid)

    def parse(value: str) -> str:
        if value not in names:
            raise argparse.ArgumentTypeError(f"unknown {kind} {value!r}; valid {kind}s: {', '.join(names)}")
        return value

    parse.__name__ = kind
    return parse


def positive(value: str) -> int:
    n = int(value)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def non_negative(value: str) -> int:
    n = int(value)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {n}")
    return n


def positive_float(value: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not x > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value!r}")
    return x


def log_file(value: str) -> str:
    if not Path(value).is_file():
        raise argparse.ArgumentTypeError(f"{value}: no such log file")
    return value


def log_or_folder(value: str) -> str:
    """A log, or a folder of logs (verify DIR, whatif DIR)."""
    if not Path(value).exists():
        raise argparse.ArgumentTypeError(f"{value}: no such log file or folder")
    return value


def zenoh_config_file(value: str) -> str:
    """An argparse type: an existing file (Zenoh itself checks what is in it when the bus is built)."""
    if not Path(value).expanduser().is_file():
        raise argparse.ArgumentTypeError(f"{value}: no such Zenoh configuration file")
    return value


def add_zenoh_config_option(p: argparse.ArgumentParser, who: str) -> None:
    """``--zenoh-config FILE`` of the verbs that open a bus: a Zenoh configuration that ``who`` (the
    sessions this verb opens) start from, so that a cell can span machines through a router with TLS and
    access control (docs/bus-security.md)."""
    p.add_argument("--zenoh-config", metavar="FILE", type=zenoh_config_file, default=None,
                   help=f"Zenoh configuration file (JSON5, JSON or YAML) for {who}: a router, TLS, access control "
                        f"(docs/zenoh/*.json5). What it sets wins; twincell's mode, endpoints and scouting fill "
                        f"only what it leaves unset (docs/bus-security.md)")


def add_task_option(p: argparse.ArgumentParser, *, required: bool = True, allow_all: bool = False,
                    default: str | None = None) -> None:
    p.add_argument("--task", type=choice("task", TASK_NAMES, allow_all), required=required and default is None,
                   default=default, help=f"one of {', '.join(TASK_NAMES)}" + (" or all" if allow_all else ""))


def add_cell_options(p: argparse.ArgumentParser, *, seed: bool = True, max_steps: bool = False,
                     no_obstacle: bool = False) -> None:
    """``--obstacle``, ``--motion`` (and ``--no-obstacle``, ``--max-steps``, ``--seed``) of a ``CellSpec``."""
    default = CellSpec()
    p.add_argument("--obstacle", type=choice("obstacle", OBSTACLE_NAMES), default=default.obstacle,
                   help=f"obstacle shape: {', '.join(OBSTACLE_NAMES)} (default {default.obstacle}, 10x10x0.3 cm)")
    if no_obstacle:
        p.add_argument("--no-obstacle", action="store_true", help="take the obstacle out of the cell")
    p.add_argument("--motion", type=choice("motion", MOTION_NAMES), default=default.motion,
                   help=f"obstacle motion: {', '.join(MOTION_NAMES)} (default {default.motion})")
    if max_steps:
        p.add_argument("--max-steps", type=positive, default=MAX_STEPS,
                       help=f"episode limit, control steps (default {MAX_STEPS})")
    if seed:
        p.add_argument("--seed", type=int, default=0, help="seed of the first episode (episode i uses seed+i)")


_PLANNER_HELP = {
    "mode": "adaptive: geometry while D_ro > D_T (less in the task zone), the policy otherwise; pure: the policy "
            "always; geometry: never the policy",
    "d_t": f"switch distance D_T, metres (default {D_T})",
    "d_f": f"safety distance D_F of the reward and the task zone, metres (default {D_F})",
    "d_s": f"step size D_S, metres (and radians) per step (default {D_S})",
    "task_zone": f"within this of the stage's grasp or goal, the switch distance is the zone's floor plus 1 s of an "
                 f"obstacle's closing speed, at most D_T, instead of D_T, metres (default {TASK_ZONE}: everywhere in "
                 f"reach; 0: the paper's switch on D_T alone)",
    "zone_floor": f"the task zone's switch distance for an obstacle not closing in, metres (default {ZONE_FLOOR}; "
                  f"D_F where it is larger and the TCP is below 10 cm, where the policy may only rise; it was D_F "
                  f"everywhere until 2026-12-24)",
    "joint_speed_cap": "the fastest any joint is commanded, rad/s (default 0: each joint's rated speed; a --robot "
                       "jaka session sets 1.884, 0.6 of JAKA's servo limit, so that the driver's cubic stays in it)",
}


def add_planner_options(p: argparse.ArgumentParser, modes: Sequence[str] = PLANNER_MODES,
                        task_zone_default: float | None = None) -> None:
    """One option per ``PlannerParams`` field: ``--mode``, ``--d-t``, ``--d-f``, ``--d-s``, ``--task-zone``,
    ``--zone-floor``, ``--joint-speed-cap``."""
    default = PlannerParams()
    for f in fields(PlannerParams):
        flag = "--" + f.name.replace("_", "-")
        value = getattr(default, f.name)
        if f.name == "mode":
            p.add_argument(flag, choices=tuple(modes), default=value, help=_PLANNER_HELP[f.name])
        else:
            if f.name == "task_zone" and task_zone_default is not None:
                value = task_zone_default
            p.add_argument(flag, type=float, default=value,
                           metavar={"d_s": "D_S", "joint_speed_cap": "RAD_S"}.get(f.name, "M"),
                           help=_PLANNER_HELP[f.name])


def cell_spec(args: argparse.Namespace, task: str | None = None) -> CellSpec:
    """The ``CellSpec`` of parsed cell options (``task`` for verbs that loop over tasks)."""
    obstacle = None if getattr(args, "no_obstacle", False) else args.obstacle
    extra = {"max_steps": args.max_steps} if getattr(args, "max_steps", None) is not None else {}
    return CellSpec(task=task or args.task, obstacle=obstacle, motion=args.motion, **extra)


def planner_params(args: argparse.Namespace) -> PlannerParams:
    """The ``PlannerParams`` of parsed planner options."""
    return PlannerParams(**{f.name: getattr(args, f.name) for f in fields(PlannerParams)})
