"""The `adageovln` command. Each subcommand is thin: it parses flags and calls the library.

Subcommands register themselves in `COMMANDS` as (name, add_arguments, run); keep the heavy
imports inside `run` so that `adageovln --help` stays fast. Bad input (any
`adageovln.errors.InputError`) is one line on stderr and exit status 2 (`main`); `--debug` shows
its traceback. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from adageovln.compute import DTYPE_CHOICES
from adageovln.evaluation.commands import COMMANDS as EVALUATION_COMMANDS

Command = tuple[str, str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]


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


def _world_run(args: argparse.Namespace) -> int:
    """Validate the config and --out, build into a temporary folder beside --out, then move it in
    place: a failed or killed build never leaves a half-written --out."""
    import dataclasses
    import os
    import shutil
    from pathlib import Path

    from adageovln.config import config_from_dict, load_config
    from adageovln.envs.world.build import WorldBuildConfig, build_world
    from adageovln.errors import RunFolderError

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
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file; pass a folder")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise RunFolderError(f"--out {out} exists and is not empty; pass --overwrite to replace it, or another --out")
    tmp = out.with_name(f"{out.name}.building.{os.getpid()}")
    try:
        summary = build_world(tmp, cfg, progress=not args.quiet)
        if out.is_dir():
            old = out.with_name(f"{out.name}.replaced.{os.getpid()}")
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old)
        else:
            tmp.rename(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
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


def _parse_size(text: str) -> tuple[int, int]:
    """'518x392' -> (width, height)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"frame size must be WIDTHxHEIGHT, e.g. 518x392, got {text!r}") from None
    return width, height


def _memory_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="vggt-1b", help="geometry preset (vggt-1b, small, tiny)")
    parser.add_argument("--size", type=_parse_size, default=(518, 392), help="frame WIDTHxHEIGHT (multiples of the patch size)")
    parser.add_argument("--steps", type=int, default=100, help="episode length in frames")
    parser.add_argument("--strategies", nargs="+", default=None, help="retention policy names (default: the paper's comparison)")
    parser.add_argument("--budget", default=None, help="override every budgeted policy's budget: 600K/800K/900K/1.2M or a token count")
    parser.add_argument("--profile", default=None, help="layer-budget profile: ghost-vggt-1b, uniform or a JSON file")
    parser.add_argument("--dtype", choices=("bf16", "fp16", "fp32"), default="bf16")
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")


def _memory_run(args: argparse.Namespace) -> int:
    from adageovln.geometry import VGGTConfig
    from adageovln.memory import MB, KVShape, TokenLayout
    from adageovln.memory.sizing import DEFAULT_STRATEGIES, memory_table

    config = VGGTConfig.preset(args.preset)
    width, height = args.size
    if width % config.patch_size or height % config.patch_size:
        raise SystemExit(f"--size {width}x{height}: both sides must be multiples of the patch size {config.patch_size}")
    layout = TokenLayout(config.num_special_tokens, height // config.patch_size, width // config.patch_size)
    shape = KVShape(config.depth, config.num_heads, config.head_dim, {"bf16": 2, "fp16": 2, "fp32": 4}[args.dtype])
    rows = memory_table(args.strategies or DEFAULT_STRATEGIES, layout, shape, args.steps, args.budget, args.profile)
    if args.json:
        import dataclasses
        import json

        print(json.dumps({"preset": args.preset, "size": [width, height], "steps": args.steps, "dtype": args.dtype,
                          "tokens_per_frame": layout.tokens_per_frame, "bytes_per_token_layer": shape.token_bytes,
                          "rows": [dataclasses.asdict(r) for r in rows]}, indent=2))
        return 0
    per_frame = layout.tokens_per_frame * shape.token_bytes * shape.num_layers / MB
    print(f"{args.preset} at {width}x{height}, {args.dtype}: {layout.tokens_per_frame} tokens/frame, "
          f"{per_frame:.2f} MB of K+V per frame over {shape.num_layers} layers; episode of {args.steps} frames (MB = 10^6 B)")
    print(f"{'strategy':<26} {'budget':>10} {'final MB':>10} {'mean MB':>10} {'peak MB':>10} {'peak cand. MB':>13}")
    for r in rows:
        budget = f"{r.total_budget:,}" if r.total_budget is not None else "-"
        mark = "" if r.exact else "  (upper bound: per-layer split follows the data)"
        print(f"{r.strategy:<26} {budget:>10} {r.final_mb:>10.2f} {r.mean_mb:>10.2f} {r.peak_mb:>10.2f} {r.peak_candidate_mb:>13.2f}{mark}")
    return 0


def _calibrate_args(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="local VGGT checkpoint folder or file (model.pt / model.safetensors)")
    source.add_argument("--preset", help="geometry preset with random weights (for trying the command only)")
    frames = parser.add_mutually_exclusive_group(required=True)
    frames.add_argument("--images", help="folder of frames (one sequence) or of sub-folders (one sequence each)")
    frames.add_argument("--world", help="built-in world folder (`adageovln world build --out DIR`): oracle rollouts")
    parser.add_argument("--dataset", default="r2r", help="with --world: r2r or rxr")
    parser.add_argument("--split", default="train", help="with --world: episode split")
    parser.add_argument("--episodes", type=int, default=13, help="with --world: number of episodes (GHOST: 13 sequences)")
    parser.add_argument("--camera-preset", default="vlnce_224", help="with --world: camera preset rendered before resizing")
    parser.add_argument("--size", type=_parse_size, default=(518, 392), help="frame WIDTHxHEIGHT the frames are resized to")
    parser.add_argument("--max-frames", type=int, default=60, help="frames per sequence (GHOST: 60)")
    parser.add_argument("--cosine", choices=("per_channel", "per_token"), default="per_channel",
                        help="per_channel: GHOST's code (default); per_token: cosine of each token's vectors")
    parser.add_argument("--name", default=None, help="profile name (default: the output file's stem)")
    parser.add_argument("--out", required=True, help="where to write the profile JSON")


def _calibrate_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from adageovln.geometry import VGGT
    from adageovln.memory.calibration import calibrate_profile, image_sequences, load_frames, world_sequences

    model = VGGT.from_pretrained(args.checkpoint) if args.checkpoint else VGGT.from_preset(args.preset)
    model.eval()
    width, height = args.size
    weights = args.checkpoint or "random " + args.preset
    if args.world:
        sequences = world_sequences(args.world, width, height, args.dataset, args.split, args.episodes,
                                    args.max_frames, args.camera_preset)
        source = f"{weights} on {args.episodes} oracle rollouts of {args.world} {args.dataset}/{args.split} at {width}x{height}"
    else:
        listed = image_sequences(args.images, width, height)
        sequences = (load_frames(s) for s in listed)
        source = f"{weights} on {len(listed)} sequences from {args.images} at {width}x{height}"
    name = args.name or Path(args.out).stem
    profile, cosines = calibrate_profile(model, sequences, name, args.cosine, args.max_frames, source=source)
    profile.save(args.out)
    print(f"{'layer':>5} {'per_token':>10} {'per_channel':>12} {'rho':>8}")
    for g, rho in enumerate(profile.proportions):
        print(f"{g:>5} {cosines.per_token[g]:>10.4f} {cosines.per_channel[g]:>12.4f} {rho:>8.4f}")
    print(f"wrote {args.out} ({args.cosine} cosine, {cosines.frames} frames)")
    return 0


def _threads(args: argparse.Namespace) -> None:
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)


def _recipe(args: argparse.Namespace, preset, name: str):
    """The run's config: `--config` (strict JSON of the dataclass) or the named `--preset`."""
    if not args.config:
        return preset(args.preset)
    from adageovln.config import load_config
    from adageovln.training.pretrain_geometry import GeometryPretrainConfig
    from adageovln.training.sft import SFTConfig

    return load_config({"GeometryPretrainConfig": GeometryPretrainConfig, "SFTConfig": SFTConfig}[name], args.config)


def _pretrain_geometry_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="small", help="recipe preset: small (the shipped GFM) or tiny")
    parser.add_argument("--config", help="a GeometryPretrainConfig JSON (strict; e.g. a run's recipe.json) instead of --preset")
    parser.add_argument("--data", required=True, help="trajectory root with depth + cameras (collect-trajectories --geometry)")
    parser.add_argument("--val-data", help="held-out trajectory root for AbsRel / delta<1.25 (e.g. world val_unseen)")
    parser.add_argument("--out", required=True, help="run folder (checkpoints/, log.jsonl, final/)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    parser.add_argument("--init", help="start from this GFM folder instead of a random init")
    _loop_args(parser, batch_help="global batch (clips per optimizer step)", val_help="validate every N steps (with --val-data)")


def _loop_args(parser: argparse.ArgumentParser, batch_help: str, val_help: str) -> None:
    """The loop / optimiser flags shared by `pretrain-geometry` and `train` (applied by `_override_loop`)."""
    parser.add_argument("--max-steps", type=int, help="steps of the run and of its cosine learning-rate schedule")
    parser.add_argument("--end-at", type=int, metavar="STEP",
                        help="end after this step with a checkpoint there, on the --max-steps schedule (a truncated "
                             "cosine); the result is {out}/checkpoints/step_N/model, and --resume with a later --end-at goes on")
    parser.add_argument("--batch", type=int, help=batch_help)
    parser.add_argument("--grad-accum", type=int)
    parser.add_argument("--lr", type=float)
    parser.add_argument("--save-every", type=int)
    parser.add_argument("--val-every", type=int, help=val_help)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's)")


def _override_loop(args: argparse.Namespace, config) -> None:
    """Apply the loop / optimiser flags shared by `pretrain-geometry` and `train` to a recipe."""
    for flag, target, name in (("max_steps", config.loop, "max_steps"), ("batch", config.loop, "global_batch"),
                               ("grad_accum", config.loop, "grad_accum"), ("save_every", config.loop, "save_every"),
                               ("val_every", config.loop, "val_every"), ("seed", config.loop, "seed"), ("lr", config.optim, "lr")):
        if getattr(args, flag) is not None:
            setattr(target, name, getattr(args, flag))


def _pretrain_geometry_run(args: argparse.Namespace) -> int:
    from adageovln.training.distributed import init_distributed, shutdown
    from adageovln.training.pretrain_geometry import geometry_preset, pretrain_geometry

    _threads(args)
    config = _recipe(args, geometry_preset, "GeometryPretrainConfig")
    config.data, config.val_data, config.init = args.data, args.val_data, args.init
    _override_loop(args, config)
    ctx = init_distributed()
    try:
        pretrain_geometry(config, args.out, resume=args.resume, ctx=ctx, end_at=args.end_at,
                          log=print if ctx.is_main else (lambda _m: None))
    finally:
        shutdown(ctx)
    return 0


def _action_repeat(text: str) -> tuple[str, int]:
    name, _, count = text.partition("=")
    if not count.isdigit() or int(count) < 1:
        raise argparse.ArgumentTypeError(f"--repeat takes ACTION=N with N >= 1 (e.g. STOP=8), got {text!r}")
    return name, int(count)


def _train_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="small", help="recipe preset: small (the shipped policy), tiny, full (GPUs)")
    parser.add_argument("--config", help="an SFTConfig JSON (strict; e.g. a run's recipe.json) instead of --preset")
    parser.add_argument("--data", required=True, nargs="+",
                        help="trajectory root(s) (annotations.json + images/), trained on together, e.g. oracle + DAgger")
    parser.add_argument("--max-trajectories", type=int, help="train on the first N trajectories of each --data root only")
    parser.add_argument("--cache", nargs="+",
                        help="GFM feature cache of each --data root (cache-features), in the same order; without it features are streamed")
    parser.add_argument("--gfm", help="frozen GFM folder (pretrain-geometry's final/); default: the preset's random GFM")
    parser.add_argument("--mapping", help="fusion mapping: hierarchical, none, single_deep, deep_x3")
    parser.add_argument("--out", required=True, help="run folder (checkpoints/, log.jsonl, final/)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    parser.add_argument("--init", help="start from this policy checkpoint folder")
    parser.add_argument("--vlm-path", help="local Qwen3.5 folder (full preset)")
    parser.add_argument("--num-history", type=int, help="history frames per prompt, memory frames per dialogue window "
                        "(processor num_history)")
    parser.add_argument("--prompt-mode", choices=["per_step", "dialogue"],
                        help="per_step: a whole prompt per step (JanusVLN); dialogue: windows of turns, every action "
                        "supervised (processor prompt_mode)")
    parser.add_argument("--window-turns", type=int, help="turns per dialogue window (processor window_turns)")
    parser.add_argument("--freeze-vision", action="store_true", help="keep the VLM vision tower frozen (JanusVLN)")
    parser.add_argument("--dtype", choices=DTYPE_CHOICES,
                        help="compute dtype: fp32, bf16 (autocast) or auto (bf16 only where the device computes it "
                        "natively: CUDA with bf16, a CPU with AMX / AVX512-BF16); default: the preset's (loop.dtype)")
    parser.add_argument("--bf16", action="store_const", const="bf16", dest="dtype", help="deprecated alias of --dtype bf16")
    parser.add_argument("--class-balance", type=float,
                        help="loss weight exponent p: weight (1/freq)^p of each sample's first action (0 plain, 1 balanced)")
    parser.add_argument("--repeat", nargs="+", metavar="ACTION=N", type=_action_repeat,
                        help="oversample: each sample whose first action is ACTION enters an epoch N times, e.g. STOP=8")
    parser.add_argument("--sharding", choices=("none", "fsdp"), default="none", help="multi-process: DDP (none) or FSDP2")
    _loop_args(parser, batch_help="global batch (samples per optimizer step, all processes)",
               val_help="validate every N steps (with --val-data and/or --val-episodes)")
    parser.add_argument("--val-episodes", help="built-in world dataset root (adageovln world build) for validation")
    parser.add_argument("--val-split", default="val_unseen")
    parser.add_argument("--val-num", type=int, default=4, help="episodes per validation")
    parser.add_argument("--val-data", help="held-out trajectory root: teacher-forced loss and accuracy every --val-every steps")
    parser.add_argument("--val-cache", help="feature cache of --val-data")


def _train_run(args: argparse.Namespace) -> int:
    from adageovln.training.distributed import init_distributed, shutdown
    from adageovln.training.sft import sft_preset, train_policy

    _threads(args)
    config = _recipe(args, sft_preset, "SFTConfig")
    config.data = args.data[0] if len(args.data) == 1 else args.data
    config.cache = args.cache[0] if args.cache and len(args.cache) == 1 else args.cache
    config.init = args.init
    config.max_trajectories = args.max_trajectories
    config.gfm = args.gfm if args.gfm is not None else config.gfm
    config.vlm_path = args.vlm_path or config.vlm_path
    if args.mapping:
        config.mapping = args.mapping
    for flag, key in ((args.num_history, "num_history"), (args.prompt_mode, "prompt_mode"),
                      (args.window_turns, "window_turns")):
        if flag is not None:
            config.processor = {**config.processor, key: flag}
    config.freeze_vision = config.freeze_vision or args.freeze_vision
    if args.dtype is not None:
        config.loop.dtype = args.dtype
    _override_loop(args, config)
    if args.class_balance is not None:
        config.class_balance = args.class_balance
    if args.repeat:
        config.repeat = dict(args.repeat)
    validators = []
    if args.val_data:
        from adageovln.training.sft import held_out_validator

        validators.append(held_out_validator(args.val_data, args.val_cache))
    if args.val_episodes:
        from adageovln.training.validation import world_validator

        validators.append(world_validator(args.val_episodes, args.val_split, args.val_num))
    validator = (lambda policy: {k: v for check in validators for k, v in check(policy).items()}) if validators else None
    ctx = init_distributed(args.sharding)
    try:
        train_policy(config, args.out, resume=args.resume, ctx=ctx, validator=validator, end_at=args.end_at,
                     log=print if ctx.is_main else (lambda _m: None))
    finally:
        shutdown(ctx)
    return 0


def _cache_args(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--gfm", help="GFM folder (pretrain-geometry's final/)")
    source.add_argument("--policy", help="policy checkpoint whose GFM to use")
    parser.add_argument("--data", required=True, help="trajectory root")
    parser.add_argument("--out", required=True, help="cache folder (resumable)")
    parser.add_argument("--depths", type=int, nargs="+", default=[11, 17, 23])
    parser.add_argument("--image-size", type=_parse_size, default=(112, 112), help="GFM input WIDTHxHEIGHT (processor gfm_image_size)")
    parser.add_argument("--retention", default="full", help="retention policy the stream runs with (build_retention name)")
    parser.add_argument("--confidences", action="store_true", help="also store depth / point confidence maps")
    parser.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default="float16")
    parser.add_argument("--limit", type=int, help="cache the first N trajectories only")
    parser.add_argument("--threads", type=int)


def _cache_run(args: argparse.Namespace) -> int:
    from adageovln.data.feature_cache import FeatureCacheConfig, build_feature_cache
    from adageovln.data.trajectories import Trajectories

    _threads(args)
    if args.gfm:
        from adageovln.geometry import VGGT

        gfm = VGGT.from_pretrained(args.gfm)
    else:
        from adageovln.policy import AdaGeoVLNPolicy

        gfm = AdaGeoVLNPolicy.from_pretrained(args.policy).gfm
    width, height = args.image_size
    config = FeatureCacheConfig(depths=tuple(args.depths), retention=args.retention, image_size=(height, width),
                                store_confidences=args.confidences, dtype=args.dtype)
    cache = build_feature_cache(gfm, Trajectories(args.data), args.out, config, limit=args.limit)
    print(f"{len(cache.index)} trajectories cached in {args.out} ({config.retention} retention)")
    return 0


def _path_range(text: str) -> tuple[int, int | None]:
    start, colon, stop = text.partition(":")
    if not colon or not start.isdigit() or not (stop.isdigit() or stop == "") or (stop and int(stop) <= int(start)):
        raise argparse.ArgumentTypeError(f"--paths takes START:STOP with START < STOP (STOP may be empty), got {text!r}")
    return int(start), int(stop) if stop else None


def _collect_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", required=True, help="dataset root (adageovln world build output) or an episode file")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--split", default="train")
    parser.add_argument("--out", required=True, help="trajectory root to write (resumable)")
    parser.add_argument("--mode", choices=("oracle", "gt", "dagger"), default="oracle",
                        help="oracle: the world's path follower; gt: replay the split's gt actions; dagger: learner drives")
    parser.add_argument("--policy", help="learner policy checkpoint (dagger)")
    parser.add_argument("--beta", type=float, default=0.0, help="dagger: probability that the teacher drives a step")
    parser.add_argument("--geometry", action="store_true", help="also store depth and cameras (geometry pretraining)")
    parser.add_argument("--limit", type=int, help="at most this many trajectories")
    parser.add_argument("--paths", type=_path_range, metavar="START:STOP",
                        help="only the split's reference paths START..STOP-1 (file order; e.g. 0:160 and 160: in two processes)")
    parser.add_argument("--stop-radius", type=float, default=0.25,
                        help="oracle/dagger: the teacher answers STOP within this many m of the goal (default 0.25, habitat's)")
    parser.add_argument("--features", metavar="CACHE",
                        help="dagger: save the learner's GFM features of every driven frame into this feature cache "
                             "as they are computed (full retention; needs --beta 0), instead of a later cache-features pass")
    parser.add_argument("--max-actions", type=int, default=498,
                        help="cut a trajectory after this many actions (default 498, StreamVLN's; oracle paths that "
                             "do not STOP by then are dropped, DAgger ones kept with the teacher's last label)")
    parser.add_argument("--learner-stop-threshold", type=float, metavar="T",
                        help="dagger: the learner's STOP rule (the Agent's stop_threshold; default argmax). inf: it never "
                             "stops, so a trajectory runs to --max-actions and also visits the states after a false STOP")
    parser.add_argument("--one-per-path", action="store_true",
                        help="one episode per path, its instructions taken in turn (path i: its episode i mod count)")
    parser.add_argument("--image-format", choices=("png", "jpg"), default="png")
    parser.add_argument("--camera-preset", default="vlnce_224", help="world camera preset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int)


def _collect_run(args: argparse.Namespace) -> int:
    from adageovln.training.validation import collect_in_world

    _threads(args)
    stats = collect_in_world(args.episodes, args.dataset, args.split, args.out, mode=args.mode, policy=args.policy,
                             beta=args.beta, with_geometry=args.geometry, limit=args.limit,
                             image_format=args.image_format, camera_preset=args.camera_preset, seed=args.seed,
                             paths=args.paths, one_per_path=args.one_per_path, stop_radius=args.stop_radius,
                             features=args.features, max_actions=args.max_actions,
                             learner_stop_threshold=args.learner_stop_threshold)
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


def _relabel_run(args: argparse.Namespace) -> int:
    from adageovln.data.relabel import relabel_root
    from adageovln.training.validation import world_env

    env, episodes = world_env(args.episodes, args.dataset, args.split, render_depth=False)
    try:
        stats = relabel_root(args.data, args.out, env, episodes, args.radius)
    except (FileNotFoundError, FileExistsError, ValueError) as exc:
        print(f"adageovln relabel-stop: {exc}", file=sys.stderr)
        return 2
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
    parser.add_argument("--max-steps", type=int, default=500, help="episode step limit (VLN-CE: 500)")
    parser.add_argument("--out", help="append per-episode records (jsonl) and write the summary beside it")
    parser.add_argument("--resume", action="store_true", help="go on with the records already in --out (same flags)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int)


def _rollouts_run(args: argparse.Namespace) -> int:
    import json

    from adageovln.training.validation import evaluate_in_world, forward_until_blocked, policy_actor, random_actor

    _threads(args)
    if args.policy:
        from adageovln.policy import AdaGeoVLNPolicy

        actor = policy_actor(AdaGeoVLNPolicy.from_pretrained(args.policy), args.retention,
                             stop_threshold=args.stop_threshold)
    else:
        actor = forward_until_blocked if args.baseline == "forward" else random_actor(args.seed)
    try:
        summary = evaluate_in_world(args.episodes, actor, args.split, args.num, args.dataset, out=args.out,
                                    max_steps=args.max_steps, resume=args.resume)
    except (FileExistsError, ValueError) as exc:
        print(f"adageovln world-rollouts: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(summary, indent=2)
    print(text)
    if args.out:
        from pathlib import Path

        Path(args.out).with_suffix(".summary.json").write_text(text + "\n")
    return 0


def _stop_sweep_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True, help="policy checkpoint folder")
    parser.add_argument("--episodes", required=True, help="world dataset root (adageovln world build)")
    parser.add_argument("--split", default="val_seen", help="the split to tune on (default val_seen; report on another)")
    parser.add_argument("--dataset", default="r2r", choices=("r2r", "rxr"))
    parser.add_argument("--num", type=int, help="episodes spread evenly over the split (default: all)")
    parser.add_argument("--retention", default="full", help="Agent retention policy")
    parser.add_argument("--max-steps", type=int, default=500, help="episode step limit (VLN-CE: 500)")
    parser.add_argument("--thresholds", type=float, nargs="+", help="P(STOP) thresholds to score (default: a grid)")
    parser.add_argument("--out", help="write the curves and the scores (JSON)")
    parser.add_argument("--threads", type=int)


def _stop_sweep_run(args: argparse.Namespace) -> int:
    import json
    import math

    from adageovln.evaluation.runner import spread_evenly
    from adageovln.evaluation.stop_sweep import DEFAULT_THRESHOLDS, markdown, score_thresholds, stop_curves
    from adageovln.policy import AdaGeoVLNPolicy, Agent
    from adageovln.training.validation import world_env

    _threads(args)
    agent = Agent(AdaGeoVLNPolicy.from_pretrained(args.policy), retention=args.retention, stop_threshold=math.inf)
    env, episodes = world_env(args.episodes, args.dataset, args.split, render_depth=False, max_steps=args.max_steps)
    try:
        records = stop_curves(env, spread_evenly(episodes, args.num), agent)
    finally:
        env.close()
    rows = score_thresholds(records, args.thresholds or DEFAULT_THRESHOLDS)
    print(markdown(rows))
    if args.out:
        from pathlib import Path

        Path(args.out).write_text(json.dumps({"policy": args.policy, "split": args.split, "max_steps": args.max_steps,
                                              "retention": args.retention, "scores": rows, "curves": records}) + "\n")
    return 0


def _validate_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--policy", required=True, help="policy checkpoint folder (e.g. a run's checkpoints/step_N/model)")
    parser.add_argument("--data", required=True, help="held-out trajectory root")
    parser.add_argument("--cache", help="its GFM feature cache (needed unless the policy has no fusion)")
    parser.add_argument("--max-samples", type=int, default=256, help="step samples, spread evenly over the set")
    parser.add_argument("--spread", type=int, default=0, metavar="N",
                        help="also print the answer position's spread across N held-out prompts per decoder layer")
    parser.add_argument("--threads", type=int)


def _validate_run(args: argparse.Namespace) -> int:
    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.training.sft import held_out_validator

    _threads(args)
    policy = AdaGeoVLNPolicy.from_pretrained(args.policy)
    result = held_out_validator(args.data, args.cache, max_samples=args.max_samples)(policy)
    print(" ".join(f"{k} {v:.4g}" for k, v in result.items()))
    if args.spread:
        from adageovln.training.sft import held_out_answer_spread

        spread = held_out_answer_spread(policy, args.data, args.cache, samples=args.spread)
        print("answer_state_spread " + " ".join(f"L{k} {v:.3g}" for k, v in enumerate(spread)))
    return 0


def _probe_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="training trajectory root")
    parser.add_argument("--cache", required=True, help="its GFM feature cache (cache-features)")
    parser.add_argument("--val-data", required=True, help="held-out trajectory root (e.g. val_unseen houses)")
    parser.add_argument("--val-cache", required=True, help="its GFM feature cache")
    parser.add_argument("--depth", type=int, default=23, help="aggregator depth whose features are probed")
    parser.add_argument("--limit", type=int, help="train on the first N trajectories of --data only")
    parser.add_argument("--readout", choices=["linear", "token_mean"], default="linear",
                        help="linear: pooled frame + change; token_mean: per-token MLP averaged over the "
                             "frame's grouped tokens (the policy's readout shape)")
    parser.add_argument("--no-position", action="store_true", help="token_mean without the token position embedding")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--out", help="write the result JSON here")
    parser.add_argument("--threads", type=int)


def _probe_run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from adageovln.training.probe import ProbeConfig, action_probe

    _threads(args)
    config = ProbeConfig(depth=args.depth, epochs=args.epochs, batch=args.batch, lr=args.lr, train_limit=args.limit,
                         readout=args.readout, position=not args.no_position)
    result = action_probe(args.data, args.cache, args.val_data, args.val_cache, config)
    print(f"{args.readout} action probe on depth-{args.depth} GFM features ({result['features']} inputs, "
          f"{result['samples']['train']} train / {result['samples']['val']} held-out frames): recall per action")
    for split in ("train", "val", "majority_baseline_val"):
        print(f"  {split:22s} " + "  ".join(f"{k} {v:.3f}" for k, v in result[split].items()))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


def _export_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="policy checkpoint folder (e.g. a run's final/)")
    parser.add_argument("target", help="new folder for the compact copy")
    parser.add_argument("--dtype", choices=("float16", "bfloat16"), default="float16")


def _export_run(args: argparse.Namespace) -> int:
    from adageovln.training.export import export_checkpoint

    sizes = export_checkpoint(args.source, args.target, args.dtype)
    print(f"{args.target}: weights {sizes['weights_bytes_before'] / 1e6:.1f} MB -> {sizes['weights_bytes_after'] / 1e6:.1f} MB")
    return 0


def _serve_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a policy folder written by save_pretrained")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (non-loopback needs an API key)")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument(
        "--api-key", default=None,
        help="required key; prefer the ADAGEOVLN_API_KEY environment variable: a key given here is visible to "
             "every user of this machine in `ps`",
    )
    parser.add_argument("--config", default=None, help="a ServerConfig JSON file; flags given here override it")
    parser.add_argument("--retention", default=None, help="retention policy of every session (default: full)")
    parser.add_argument("--retention-kwargs", default=None, help='JSON, e.g. \'{"budgets": 4096}\'')
    parser.add_argument("--max-sessions", type=int, default=None)
    parser.add_argument("--idle-timeout", type=float, default=None, help="seconds without a message")
    parser.add_argument("--device", default="cpu", help="torch device of the policy, e.g. cuda:0")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads of each inference worker")
    parser.add_argument("--workers", type=int, default=None,
                        help="inference worker threads (sessions stepping at once; default 1, more for a GPU)")


def _json_flag(flag: str, text: str):
    import json

    from adageovln.errors import ConfigError

    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{flag} {text!r} is not valid JSON ({exc}); e.g. '{{\"budgets\": 4096}}'") from None


def _serve_run(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    import os
    from pathlib import Path

    from adageovln.config import read_json
    from adageovln.errors import ConfigError
    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.serving import PolicyServer, ServerConfig
    from adageovln.serving.config import check_port_free

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    fields = read_json(args.config, "a JSON object of ServerConfig fields") if args.config else {}
    if not isinstance(fields, dict):
        raise ConfigError(f"{args.config}: expected a JSON object of ServerConfig fields, got a {type(fields).__name__}")
    overrides = {
        "host": args.host,
        "port": args.port,
        "api_key": args.api_key or os.environ.get("ADAGEOVLN_API_KEY") or fields.get("api_key"),
        "retention": args.retention,
        "retention_kwargs": _json_flag("--retention-kwargs", args.retention_kwargs) if args.retention_kwargs else None,
        "max_sessions": args.max_sessions,
        "idle_timeout_s": args.idle_timeout,
        "torch_threads": args.threads,
        "workers": args.workers,
    }
    fields.update({k: v for k, v in overrides.items() if v is not None})
    config = ServerConfig.from_dict(fields, args.config or "serve flags")
    check_port_free(config.host, config.port)  # before the model load, which takes seconds
    policy = AdaGeoVLNPolicy.from_pretrained(args.checkpoint).to(args.device)
    server = PolicyServer(policy, config, name=Path(args.checkpoint).resolve().name)
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0


COMMANDS: list[Command] = [
    ("info", "print versions, devices and what is available", _info_args, _info_run),
    ("world", "the built-in navigation world (`world build --out DIR`)", _world_args, _world_run),
    ("metrics", "recompute VLN-CE metrics offline from saved trajectories and a gt file", _metrics_args, _metrics_run),
    ("serve", "serve a policy checkpoint to robots over WebSocket (msgpack)", _serve_args, _serve_run),
    ("memory", "predicted GFM-KV bytes of each retention strategy (size your GPU)", _memory_args, _memory_run),
    ("calibrate-budget", "derive per-layer budget proportions from a GFM (GHOST's cosine rule)", _calibrate_args, _calibrate_run),
    ("pretrain-geometry", "pretrain a small GFM on rendered depth, points and poses (VGGT losses)", _pretrain_geometry_args,
     _pretrain_geometry_run),
    ("train", "policy SFT with the GFM frozen (teacher forcing on action tokens)", _train_args, _train_run),
    ("cache-features", "compute the frozen GFM's features of a trajectory root once (resumable)", _cache_args, _cache_run),
    ("collect-trajectories", "training trajectories in the built-in world: oracle, gt replay or DAgger", _collect_args,
     _collect_run),
    ("export-checkpoint", "copy a checkpoint with float16 weights (half the size; loads unchanged)", _export_args,
     _export_run),
    ("validate-sft", "teacher-forced loss, accuracy and AUC per action of a policy on held-out trajectories",
     _validate_args, _validate_run),
    ("probe-actions", "how well a small probe reads the oracle's actions from cached GFM features (held out)",
     _probe_args, _probe_run),
    ("relabel-stop", "label STOP at every frame of collected trajectories within R m of the goal", _relabel_args,
     _relabel_run),
    ("stop-sweep", "score P(STOP) thresholds of a policy exactly from one rollout per episode with STOP ruled out",
     _stop_sweep_args, _stop_sweep_run),
    ("world-rollouts", "SR / SPL / NE / OS / nDTW of a policy or a trivial baseline on world episodes", _rollouts_args,
     _rollouts_run),
    *EVALUATION_COMMANDS,
]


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
    try:
        return int(args._run(args) or 0)
    except InputError as exc:
        if args.debug:
            raise
        print(f"adageovln {args.command}: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
