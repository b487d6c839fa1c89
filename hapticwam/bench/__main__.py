"""``python -m hapticwam.bench <subcommand> [--json FILE] ...``: measured numbers as JSON.

Each subcommand lives in its own module ``hapticwam.bench.<name>`` with
``add_parser(subparsers, parents) -> argparse.ArgumentParser`` and ``run(args) -> dict``; add
its name to :data:`SUBCOMMANDS` to register it.  The dispatcher prints the result and, with
``--json FILE``, writes it there (atomically).
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

from hapticwam import fileio

SUBCOMMANDS = ("train", "sim", "dp", "replan", "eval")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", metavar="FILE", help="also write the result as JSON to FILE")
    parser = argparse.ArgumentParser(prog="python -m hapticwam.bench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(SUBCOMMANDS) + "}")
    for name in SUBCOMMANDS:
        mod = importlib.import_module(f"hapticwam.bench.{name}")
        p = mod.add_parser(sub, [common])
        p.set_defaults(_run=mod.run)
    return parser


def write_json(path, result: dict) -> None:
    fileio.write_json(path, result, indent=1)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    result = args._run(args)
    print(json.dumps(result, indent=1))
    if args.json:
        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
