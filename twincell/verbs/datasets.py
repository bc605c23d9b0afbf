"""``twincell datasets``: the catalog over a folder of logs, and the golden episodes.

    twincell datasets list --where task=pick_place
    twincell datasets list runs/ --scan          # read every record of every log, not their summaries
    twincell datasets bless datasets --only collision
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from replay.datasets import MANIFEST, bless, catalog, filter_rows, show
from twincell.errors import ConfigError
from twincell.verbs.session import session_config_of

HELP = "a catalog over a folder of logs; the golden episodes"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("datasets", help=HELP)
    dsub = p.add_subparsers(dest="action", required=True)
    d = dsub.add_parser("list", help=HELP)
    d.add_argument("dir", nargs="?", default="datasets")
    d.add_argument("--where", action="append", default=[], metavar="FIELD=VALUE",
                   help="filter, e.g. task=pick_place outcome=collision (repeatable)")
    d.add_argument("--scan", action="store_true",
                   help="read every record of every log and check every chunk, not the logs' summaries and the chunks "
                        "that hold their episode events (the same rows for intact logs; finds damage in any chunk)")
    d.add_argument("--json", action="store_true")
    d = dsub.add_parser("show", help=HELP)
    d.add_argument("name", help="a log in the folder (file name or path)")
    d.add_argument("dir", nargs="?", default="datasets")
    d.add_argument("--json", action="store_true")
    d = dsub.add_parser("bless", help=HELP)
    d.add_argument("dir", nargs="?", default="datasets")
    d.add_argument("--only", action="append", default=[], metavar="NAME", help="only this golden episode")
    d.add_argument("--json", action="store_true")
    return p


def _print_rows(rows: list[dict]) -> None:
    print(f"{'name':<18}{'ep':>3}  {'task':<13}{'obstacle':<12}{'motion':<7}{'outcome':<11}{'seed':>11}"
          f"{'seconds':>8}{'steps':>6}{'MB':>7}  {'images':<8}{'status':<11}{'manifest'}")
    for r in rows:
        print(f"{r['name']:<18}{_fmt(r['episode']):>3}  {_fmt(r['task']):<13}{_fmt(r['obstacle']):<12}"
              f"{_fmt(r['motion']):<7}{_fmt(r['outcome']):<11}{_fmt(r['seed']):>11}{_fmt(r['duration'], '.2f'):>8}"
              f"{_fmt(r['steps']):>6}{r['size'] / 1e6:>7.2f}  {_fmt(r['images']):<8}{r['status']:<11}"
              f"{_fmt(r['manifest'])}")


# -- the verb ----------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    if args.action == "list":
        rows = filter_rows(catalog(args.dir, progress=not args.json, scan=args.scan), args.where)
        if args.json:
            print(json.dumps(rows))
        elif rows:
            _print_rows(rows)
        else:
            print(f"no logs in {args.dir}" + (" match " + " and ".join(args.where) if args.where else ""))
        return 0
    if args.action == "show":
        out = show(args.name, args.dir)
        if args.json:
            print(json.dumps(out))
            return 0
        _print_rows(out["episodes"])
        info = out["info"]
        if "error" in info:
            print(f"\nunreadable: {info['error']}")
        else:
            for d in info["damage"]:
                print(f"\ndamaged at byte {d['offset']}: {d['reason']} (twincell recover {out['file']} -o fixed.mcap)")
        entry = out["manifest"]
        if entry is None:
            print(f"\nnot in {Path(args.dir) / MANIFEST}")
        else:
            print(f"\nshows:       {entry.get('shows')}\ncommand:     {entry.get('command')}\n"
                  f"regenerate:  {entry.get('regenerate')}\nimages:      {entry.get('images')}\n"
                  f"sha256:      {entry.get('sha256')} ({out['episodes'][0]['manifest']})")
        return 0
    if args.action == "bless":
        from tqdm import tqdm

        result = bless(args.dir, session_config_of, args.only,
                       progress=(lambda line: None) if args.json else tqdm.write, bar=not args.json)
        if args.json:
            print(json.dumps(result))
        else:
            print(f"\nblessed {len(result['blessed'])}: {', '.join(result['blessed']) or 'none'}; "
                  f"manifest {Path(args.dir) / MANIFEST}")
            for name, why in result["problems"].items():
                print(f"  {name}: {why}", file=sys.stderr)
        return 1 if result["problems"] else 0
    raise ConfigError(f"unknown datasets action {args.action!r}")


def _fmt(value, spec: str = "") -> str:
    return "-" if value is None else format(value, spec)
