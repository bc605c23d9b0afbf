"""``twincell urdf``: the JAKA Zu3 and gripper URDF the twin builds from the robot's facts, for viewers.

    twincell urdf -o jaka_zu3.urdf
"""

from __future__ import annotations

import argparse

HELP = "write the generated JAKA Zu3 + gripper URDF for viewers"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("urdf", help=HELP)
    p.add_argument("-o", "--output", default="jaka_zu3.urdf")
    return p


def run(args: argparse.Namespace) -> int:
    from twin.robot import write_urdf

    print(write_urdf(args.output))
    return 0
