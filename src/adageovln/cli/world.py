"""The built-in world's commands: build, rollouts, trajectory collection, STOP relabelling, stop sweep."""

from __future__ import annotations

import argparse

from adageovln.cli.common import Command, add_threads, path_range, set_threads
from adageovln.constants import DEFAULT_CAMERA_PRESET, MAX_STEPS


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
    build.add_argument("--overwrite", action="store_true", help="replace an existing non-empty --out (once the build is done)")
    build.add_argument("--quiet", action="store_true")
    siblings = sub.add_parser("siblings", help="new R2R paths from the start poses of a split's paths to goals in "
                              "other rooms, written as a new split of the same build (language-grounding data)")
    siblings.add_argument("--root", required=True, help="the build folder (`world build --out`)")
    siblings.add_argument("--split", default="train", help="the split whose paths give the start poses (default train)")
    siblings.add_argument("--out-split", help="name of the new split (default {split}_siblings)")
    siblings.add_argument("--paths", type=path_range, metavar="START:STOP", help="only these source paths (file order)")
    siblings.add_argument("--instructions-per-path", type=int, help="default: the build's")
    siblings.add_argument("--seed", type=int, default=0)
    siblings.add_argument("--quiet", action="store_true")
    views = sub.add_parser("views", help="random views of freshly generated houses (none of a build's), labelled by "
                           "their pose: a trajectory root OUT/frames and its houses OUT/scenes for pretrain-vision")
    views.add_argument("--out", required=True, help="output folder (frames/, scenes/); resumes one written before")
    views.add_argument("--houses", type=int, required=True, help="houses to generate")
    views.add_argument("--per-house", type=int, default=50, help="views of each house (default 50)")
    views.add_argument("--first-index", type=int, default=0, help="index of the first house (default 0)")
    views.add_argument("--seed", type=int, default=0)
    views.add_argument("--camera-preset", default=DEFAULT_CAMERA_PRESET)
    views.add_argument("--quiet", action="store_true")


def _world_run(args: argparse.Namespace) -> int:
    if args.world_command == "siblings":
        return _siblings_run(args)
    if args.world_command == "views":
        from adageovln.envs.world.views import write_views

        stats = write_views(args.out, args.houses, args.per_house, args.seed, args.first_index, args.camera_preset,
                            progress=not args.quiet)
        print(f"{args.out}: {stats.houses} houses written ({stats.frames} views), {stats.skipped_existing} written before, "
              f"{stats.unconnected} indices without a connected house skipped")
        return 0
    import dataclasses

    from adageovln.config import config_from_dict, load_config
    from adageovln.envs.world.build import WorldBuildConfig, build_world_in_place

    data = dataclasses.asdict(load_config(WorldBuildConfig, args.config) if args.config else WorldBuildConfig())
    for name in ("seed", "train_houses", "val_unseen_houses"):
        if getattr(args, name) is not None:
            data[name] = getattr(args, name)
    for kind in ("r2r", "rxr"):
        for split in ("train", "val_seen", "val_unseen"):
            value = getattr(args, f"{kind}_{split}_paths")
            if value is not None:
                data[f"{kind}_paths"] = {**data[f"{kind}_paths"], split: value}
    cfg = config_from_dict(WorldBuildConfig, data, args.config or "world build flags")
    summary = build_world_in_place(args.out, cfg, overwrite=args.overwrite, progress=not args.quiet)
    for key, stats in summary["datasets"].items():
        print(f"{key:<16} {stats['episodes']:>6} episodes  {stats['paths']:>5} paths  "
              f"oracle SPL {stats['mean_oracle_spl'] or 0:.3f}  {stats['mean_words'] or 0:.0f} words")
    print(f"built in {summary['build_seconds']} s -> {args.out}")
    return 0


def _siblings_run(args: argparse.Namespace) -> int:
    from adageovln.envs.world.siblings import build_siblings

    summary = build_siblings(args.root, args.split, args.out_split, args.paths, args.instructions_per_path, args.seed,
                             progress=not args.quiet)
    print(f"{summary['split']}: {summary['episodes']} episodes over {summary['paths']} sibling paths of "
          f"{summary['source_paths']} {summary['source_split']} paths ({summary['dropped_paths']} had none) "
          f"-> {args.root}/r2r/{summary['split']}")
    return 0


def _collect_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", required=True, help="dataset root (adageovln world build output) or an episode file")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--split", default="train")
    parser.add_argument("--out", required=True, help="trajectory root to write (resumable)")
    parser.add_argument("--mode", choices=("oracle", "gt", "dagger"), default="oracle",
                        help="oracle: the world's path follower; gt: replay the split's gt actions; dagger: learner drives")
    parser.add_argument("--teacher", choices=("route", "explorer"), default="route",
                        help="oracle/dagger: who labels (and in oracle mode drives). route: the geodesic follower of "
                             "the gt route; explorer: finds the route's next room by looking through the doorways of "
                             "the room it stands in, nearest first (labels the frames can explain)")
    parser.add_argument("--policy", help="learner policy checkpoint (dagger)")
    parser.add_argument("--beta", type=float, default=0.0, help="dagger: probability that the teacher drives a step")
    parser.add_argument("--geometry", action="store_true", help="also store depth and cameras (geometry pretraining)")
    parser.add_argument("--limit", type=int, help="at most this many trajectories")
    parser.add_argument("--paths", type=path_range, metavar="START:STOP",
                        help="only the split's reference paths START..STOP-1 (file order; e.g. 0:160 and 160: in two processes)")
    parser.add_argument("--stop-radius", type=float, default=0.25,
                        help="oracle/dagger: the teacher answers STOP within this many m of the goal (default 0.25, habitat's)")
    parser.add_argument("--features", metavar="CACHE",
                        help="dagger: save the learner's GFM features of every driven frame into this feature cache "
                             "as they are computed (full retention; with --beta > 0 it streams the teacher's steps too), instead "
                             "of a later cache-features pass")
    parser.add_argument("--max-actions", type=int, default=498,
                        help="cut a trajectory after this many actions (default 498, StreamVLN's; oracle paths that "
                             "do not STOP by then are dropped, DAgger ones kept with the teacher's last label)")
    parser.add_argument("--learner-stop-threshold", type=float, metavar="T",
                        help="dagger: the learner's STOP rule (the Agent's stop_threshold; default argmax). inf: it never "
                             "stops, so a trajectory runs to --max-actions and also visits the states after a false STOP")
    parser.add_argument("--learner-stop-after-forward", type=int, default=0, metavar="N",
                        help="dagger: no learner STOP before N MOVE_FORWARD actions (`eval --stop-after-forward`; "
                             "default 0, off)")
    parser.add_argument("--learner-turn-when-blocked", action="store_true",
                        help="dagger: after a forward move that left the view unchanged the learner may not answer "
                             "MOVE_FORWARD first (`eval --turn-when-blocked`)")
    parser.add_argument("--one-per-path", action="store_true",
                        help="one episode per path, its instructions taken in turn (path i: its episode i mod count)")
    parser.add_argument("--image-format", choices=("png", "jpg"), default="png")
    parser.add_argument("--camera-preset", default=DEFAULT_CAMERA_PRESET, help="world camera preset")
    parser.add_argument("--seed", type=int, default=0)
    add_threads(parser)


def _collect_run(args: argparse.Namespace) -> int:
    from adageovln.training.collection import collect_in_world

    set_threads(args)
    stats = collect_in_world(args.episodes, args.dataset, args.split, args.out, mode=args.mode, policy=args.policy,
                             beta=args.beta, with_geometry=args.geometry, limit=args.limit,
                             image_format=args.image_format, camera_preset=args.camera_preset, seed=args.seed,
                             paths=args.paths, one_per_path=args.one_per_path, stop_radius=args.stop_radius,
                             features=args.features, max_actions=args.max_actions,
                             learner_stop_threshold=args.learner_stop_threshold,
                             learner_stop_after_forward=args.learner_stop_after_forward,
                             learner_turn_when_blocked=args.learner_turn_when_blocked, teacher=args.teacher)
    print(f"written {stats.written} trajectories ({stats.frames} frames), skipped {stats.skipped_existing} existing, "
          f"dropped {stats.dropped}")
    return 0


def _relabel_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="trajectory root written by collect-trajectories")
    parser.add_argument("--out", required=True, help="new trajectory root (annotations + links to the frames)")
    parser.add_argument("--episodes", required=True, help="the world dataset root the trajectories were collected in")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--split", default="train")
    parser.add_argument("--radius", type=float, required=True, help="label STOP at every frame closer than this (m, geodesic)")
    parser.add_argument("--in-view", type=float, metavar="M",
                        help="label STOP only where the frame also sees the instruction's goal landmark within M m "
                             "(the goal's room where it names no landmark); needs recorded poses (default: off)")


def _relabel_run(args: argparse.Namespace) -> int:
    from adageovln.evaluation.world_eval import world_env
    from adageovln.training.relabel import relabel_root

    env, episodes = world_env(args.episodes, args.dataset, args.split, render_depth=False)
    try:
        stats = relabel_root(args.data, args.out, env, episodes, args.radius, args.in_view)
    finally:
        env.close()
    print(f"{args.out}: {stats.trajectories} trajectories, {stats.frames} frames, {stats.relabelled} relabelled STOP, "
          f"{stats.stop_labels} STOP labels in all ({100 * stats.stop_labels / max(stats.frames, 1):.1f}%); "
          f"the feature cache of {args.data} serves it unchanged")
    return 0


def _rollouts_args(parser: argparse.ArgumentParser) -> None:
    actor = parser.add_mutually_exclusive_group(required=True)
    actor.add_argument("--policy", help="policy checkpoint folder (runs the streaming Agent)")
    actor.add_argument("--baseline", choices=("forward", "random"), help="forward: MOVE_FORWARD until blocked, then STOP")
    parser.add_argument("--episodes", required=True, help="world dataset root (adageovln world build)")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--num", type=int, help="episodes spread evenly over the split (default: all)")
    parser.add_argument("--retention", default="full", help="Agent retention policy")
    parser.add_argument("--stop-threshold", type=float,
                        help="decision rule: STOP exactly when P(STOP) >= this, else the best other action (default: argmax, the paper's decoding)")
    parser.add_argument("--max-steps", type=int, default=MAX_STEPS, help="episode step limit (VLN-CE: 500)")
    parser.add_argument("--out", help="append per-episode records (jsonl) and write the summary beside it")
    parser.add_argument("--resume", action="store_true", help="go on with the records already in --out (same flags)")
    parser.add_argument("--seed", type=int, default=0)
    add_threads(parser)


def _rollouts_run(args: argparse.Namespace) -> int:
    import json

    from adageovln.evaluation.rollouts import forward_until_blocked, policy_actor, random_actor
    from adageovln.evaluation.world_eval import evaluate_in_world

    set_threads(args)
    if args.policy:
        from adageovln.policy import AdaGeoVLNPolicy

        actor = policy_actor(AdaGeoVLNPolicy.from_pretrained(args.policy), args.retention,
                             stop_threshold=args.stop_threshold)
    else:
        actor = forward_until_blocked if args.baseline == "forward" else random_actor(args.seed)
    summary = evaluate_in_world(args.episodes, actor, args.split, args.num, args.dataset, out=args.out,
                                max_steps=args.max_steps, resume=args.resume)
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        from pathlib import Path

        Path(args.out).with_suffix(".summary.json").write_text(text + "\n")
    return 0


COMMANDS: list[Command] = [
    ("world", "the built-in navigation world (`world build --out DIR`)", _world_args, _world_run),
    ("collect-trajectories", "training trajectories in the built-in world: oracle, gt replay or DAgger", _collect_args,
     _collect_run),
    ("relabel-stop", "label STOP at every frame of collected trajectories within R m of the goal", _relabel_args,
     _relabel_run),
    ("world-rollouts", "SR / SPL / NE / OS / nDTW of a policy or a trivial baseline on world episodes", _rollouts_args,
     _rollouts_run),
]
