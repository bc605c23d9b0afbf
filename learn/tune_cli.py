"""``twincell tune``: placeholder until the BO tuner lands (issue 7)."""

from __future__ import annotations

import argparse


def add_tune_parser(sub: argparse._SubParsersAction) -> None:
    """Register the ``tune`` verb."""
    p = sub.add_parser("tune", help="tune D_T, D_F, D_S by Bayesian optimisation (not built yet)")

    def run(args: argparse.Namespace) -> int:
        from twincell.errors import TwincellError

        raise TwincellError("tune is not built yet")

    p.set_defaults(func=run)
