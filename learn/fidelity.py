"""How closely the kinematic training cell follows the twin (``CellFidelity``), and its command-line options, shared
by ``twincell train``, ``twincell eval --kinematic`` and ``python -m learn.ship``. Light on purpose: the CLI builds
its parsers from here without loading the cell."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from twincell.errors import ConfigError

__all__ = ["CellFidelity", "add_fidelity_options", "fidelity_from"]


@dataclass(frozen=True)
class CellFidelity:
    """Where the kinematic cell can follow the twin more closely than the cell every shipped recipe trained in (the
    defaults), at a cost in speed. ``collision_checks``: collision tests along each control step's way (1: at its end
    only, where a link can cross the 3 mm plate unseen between two tests; the twin's contacts see every crossing).
    ``speed_limit``: the joints move at most their rated speed a step, a branch change carried through, as the twin's
    ``planning.control.JointMotion`` moves them; without it the arm is at each IK solution at once, a step the twin
    takes several for (in 3D, 29% of the shipped button_press policy's steps). ``contacts``: the fingers meet the
    parts as the twin's physics has them where this cell was seen to allow what the twin does not: pick_place's part
    is taken only from between the fingers as they close past it (shut beforehand they land on it; up to 1 cm off
    the TCP, ``learn.kinematic_cell._GRASP_REACH``, it is still caught), fingers coming down onto cube_push's cube
    knock it over, and a push needs the fingers' centre on the cube's face. A pure policy learns what only this cell
    allows (a SAC cube_push policy succeeds in 43% of kinematic episodes, 13% with contacts, 2% in the twin); the
    adaptive split leaves manipulation to the geometry planner, which opens, comes to the part, closes and pushes
    from behind either way."""

    collision_checks: int = 1
    speed_limit: bool = False
    contacts: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.collision_checks, bool) or not isinstance(self.collision_checks, int) or \
                self.collision_checks < 1:
            raise ConfigError(f"--collision-checks (collision tests per control step) must be a whole number >= 1 (1: "
                              f"at the step's end only), got {self.collision_checks!r}")
        for name in ("speed_limit", "contacts"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")

    def header(self) -> dict:
        """The settings that differ from the defaults, for a policy file's header (a default run's is as it was)."""
        return {k: v for k, v in vars(self).items() if v != getattr(CellFidelity, k)}

    def flags(self) -> list[str]:
        """The same as ``twincell train`` flags."""
        return ((["--collision-checks", str(self.collision_checks)] if self.collision_checks != 1 else [])
                + (["--speed-limit"] if self.speed_limit else []) + (["--contacts"] if self.contacts else []))


def add_fidelity_options(p: argparse.ArgumentParser, who: str) -> None:
    """``CellFidelity``'s settings as options, spelled as ``CellFidelity.flags`` writes them; ``who`` starts each help
    line (which cell or stage they set)."""
    p.add_argument("--collision-checks", type=int, default=1, metavar="K",
                   help=f"{who}: collision tests along each control step's way (default 1: at its end)")
    p.add_argument("--speed-limit", action="store_true",
                   help=f"{who}: joints at most their rated speed a step, as in the twin (default: at each IK "
                        "solution at once)")
    p.add_argument("--contacts", action="store_true",
                   help=f"{who}: the fingers meet the parts as in the twin: pick_place's part taken only from "
                        "between the fingers, fingers landing on cube_push's cube knock it over, a push only with the "
                        "fingers on its face")


def fidelity_from(args: argparse.Namespace) -> CellFidelity:
    """The ``CellFidelity`` of parsed ``add_fidelity_options``."""
    return CellFidelity(collision_checks=args.collision_checks, speed_limit=args.speed_limit, contacts=args.contacts)
