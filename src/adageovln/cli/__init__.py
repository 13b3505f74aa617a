"""The `adageovln` command. Each subcommand is thin: it parses flags and calls the library.

The subcommands live by area in this package (`info`, `world`, `memory`, `training`, `serving`,
`evaluation`), each listing its `COMMANDS` as (name, help, add_arguments, run); keep the heavy
imports inside `run` so that `adageovln --help` stays fast. Bad input (any
`adageovln.errors.InputError`) is one line on stderr and exit status 2 (`main`); `--debug` shows
its traceback. Any other exception is a bug and keeps its traceback. `kill` (SIGTERM) stops a
command as Ctrl-C does: its writers flush what it finished, and it exits with status 130.
"""

from __future__ import annotations

import argparse
import signal
import sys

from adageovln.cli import evaluation, info, memory, serving, training, world
from adageovln.cli.common import Command

_BY_NAME = {c[0]: c for area in (info, world, memory, training, serving, evaluation) for c in area.COMMANDS}
# the order of `adageovln --help`
_ORDER = ("info", "world", "metrics", "serve", "serve-replay", "memory", "calibrate-budget", "pretrain-geometry", "pretrain-vision", "train-goal-detector", "train",
          "cache-features", "collect-trajectories", "export-checkpoint", "fit-route-distance", "goal-room-words", "grow-policy", "validate-sft", "mark-partings", "mark-label-changes", "mark-looks",
          "probe-actions", "relabel-stop",
          "world-rollouts", "eval", "stop-rules", "stop-signal", "ablate", "report", "compare", "merge")
COMMANDS: list[Command] = sorted(_BY_NAME.values(), key=lambda command: _ORDER.index(command[0]))


def build_parser() -> argparse.ArgumentParser:
    debug = "show the traceback of a bad-input error (a bug's traceback is always shown)"
    parser = argparse.ArgumentParser(prog="adageovln", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help=debug)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text, add_arguments, run in COMMANDS:
        p = sub.add_parser(name, help=help_text)
        add_arguments(p)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug)
        p.set_defaults(_run=run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; bad input is one line `adageovln CMD: error: ...` on stderr and status 2."""
    from adageovln.errors import InputError

    args = build_parser().parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"adageovln {args.command}: interrupted; what it had finished is kept", file=sys.stderr)
        return 130
    except InputError as exc:
        if args.debug:
            raise
        print(f"adageovln {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupt(signum, frame) -> None:
    """SIGTERM handler: raise KeyboardInterrupt, so that `finally` blocks flush what a command wrote."""
    raise KeyboardInterrupt(f"signal {signum}")
