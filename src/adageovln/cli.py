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


def _world_args(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="world_command", required=True)
    build = sub.add_parser("build", help="build R2R-CE / RxR-CE-format datasets over generated houses into a folder")
    build.add_argument("--out", required=True, help="output folder (r2r/, rxr/, scenes/, summary.json)")
    build.add_argument("--config", help="a WorldBuildConfig JSON file (strict); flags below override it")
    build.add_argument("--seed", type=int)
    build.add_argument("--train-houses", type=int)
    build.add_argument("--val-unseen-houses", type=int)
    for kind in ("r2r", "rxr"):
        for split in ("train", "val_seen", "val_unseen"):
            build.add_argument(f"--{kind}-{split.replace('_', '-')}-paths", type=int, dest=f"{kind}_{split}_paths",
                               help=f"number of {kind} {split} paths")
    build.add_argument("--quiet", action="store_true")


def _world_run(args: argparse.Namespace) -> int:
    from adageovln.envs._config import load_config
    from adageovln.envs.world.build import WorldBuildConfig, build_world

    cfg = load_config(WorldBuildConfig, args.config) if args.config else WorldBuildConfig()
    for name in ("seed", "train_houses", "val_unseen_houses"):
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    for kind in ("r2r", "rxr"):
        sizes = getattr(cfg, f"{kind}_paths")
        for split in ("train", "val_seen", "val_unseen"):
            value = getattr(args, f"{kind}_{split}_paths")
            if value is not None:
                setattr(sizes, split, value)
    summary = build_world(args.out, cfg, progress=not args.quiet)
    for key, stats in summary["datasets"].items():
        print(f"{key:<16} {stats['episodes']:>6} episodes  {stats['paths']:>5} paths  "
              f"oracle SPL {stats['mean_oracle_spl'] or 0:.3f}  {stats['mean_words'] or 0:.0f} words")
    print(f"built in {summary['build_seconds']} s -> {args.out}")
    return 0


def _metrics_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trajectories", required=True, help="a .jsonl of per-episode trajectory records")
    parser.add_argument("--gt", help="the {split}_gt.json.gz file (enables nDTW / SDTW)")
    parser.add_argument("--exact-dtw", action="store_true", help="exact DTW instead of fastdtw (radius 1)")
    parser.add_argument("--success-distance", type=float, default=3.0)
    parser.add_argument("--out", help="write {summary, episodes} JSON here")


def _metrics_run(args: argparse.Namespace) -> int:
    import json

    from adageovln.evaluation.metrics import MetricsConfig, recompute

    config = MetricsConfig(success_distance=args.success_distance, exact_dtw=args.exact_dtw)
    episodes, summary = recompute(args.trajectories, args.gt, config)
    print(f"{summary['episodes']} episodes")
    for key, mean in summary["mean"].items():
        bad = summary["non_finite"][key]
        shown = "n/a" if mean is None else f"{mean:.4f}"
        print(f"  {key:<24} {shown:>10}" + (f"   ({bad} non-finite, excluded)" if bad else ""))
    if args.out:
        from pathlib import Path

        Path(args.out).write_text(json.dumps({"summary": summary, "episodes": episodes}, indent=2) + "\n")
    return 0


COMMANDS: list[Command] = [
    ("info", "print versions, devices and what is available", _info_args, _info_run),
    ("world", "the built-in navigation world (`world build --out DIR`)", _world_args, _world_run),
    ("metrics", "recompute VLN-CE metrics offline from saved trajectories and a gt file", _metrics_args, _metrics_run),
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
