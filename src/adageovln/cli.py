"""The `adageovln` command. Each subcommand is thin: it parses flags and calls the library.

Subcommands register themselves in `COMMANDS` as (name, add_arguments, run); keep the heavy
imports inside `run` so that `adageovln --help` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

Command = tuple[str, str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]


def _info_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")


def _info_run(args: argparse.Namespace) -> int:
    from adageovln.info import collect_info, format_info

    info = collect_info()
    if args.json:
        import json

        print(json.dumps(info, indent=2))
    else:
        print(format_info(info))
    return 0


COMMANDS: list[Command] = [
    ("info", "print versions, devices and what is available", _info_args, _info_run),
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="adageovln", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text, add_arguments, run in COMMANDS:
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
