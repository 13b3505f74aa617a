"""What the subcommands share: the command table's row type and small flag parsers."""

from __future__ import annotations

import argparse
from collections.abc import Callable

# (name, help, add_arguments(parser), run(args) -> exit status)
Command = tuple[str, str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]


def parse_size(text: str) -> tuple[int, int]:
    """'518x392' -> (width, height)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"frame size must be WIDTHxHEIGHT, e.g. 518x392, got {text!r}") from None
    return width, height


def add_threads(parser: argparse.ArgumentParser, **kwargs) -> None:
    """The `--threads N` flag (torch CPU threads; `kwargs`: its default and help), applied by
    `set_threads` or handed to the library's config."""
    parser.add_argument("--threads", type=int, **kwargs)


def add_device(parser: argparse.ArgumentParser, **kwargs) -> None:
    """The `--device` flag (a torch device name; `kwargs`: its default and help)."""
    parser.add_argument("--device", **kwargs)


def set_threads(args: argparse.Namespace) -> None:
    """`--threads N`: torch's intra-op threads (unset: torch's default)."""
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)


def json_flag(flag: str, text: str):
    """The JSON value of `flag`'s `text`, or a ConfigError naming the flag."""
    import json

    from adageovln.errors import ConfigError

    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{flag} {text!r} is not valid JSON ({exc}); e.g. '{{\"budgets\": 4096}}'") from None


def path_range(text: str) -> tuple[int, int | None]:
    """'START:STOP' (STOP may be empty) -> (start, stop or None), the `--paths` flags' range."""
    start, colon, stop = text.partition(":")
    if not colon or not start.isdigit() or not (stop.isdigit() or stop == "") or (stop and int(stop) <= int(start)):
        raise argparse.ArgumentTypeError(f"--paths takes START:STOP with START < STOP (STOP may be empty), got {text!r}")
    return int(start), int(stop) if stop else None
