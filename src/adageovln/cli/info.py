"""`adageovln info`."""

from __future__ import annotations

import argparse

from adageovln.cli.common import Command


def _info_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")
    parser.add_argument("--no-rates", action="store_true", help="skip measuring the fp32 / bf16 matmul rates")


def _info_run(args: argparse.Namespace) -> int:
    from adageovln.info import collect_info, format_info

    info = collect_info(rates=not args.no_rates)
    if args.json:
        import json

        print(json.dumps(info, indent=2))
    else:
        print(format_info(info))
    return 0


COMMANDS: list[Command] = [
    ("info", "print versions, devices and what is available", _info_args, _info_run),
]
