"""GFM-KV memory commands: the predicted bytes per strategy and the budget calibration."""

from __future__ import annotations

import argparse

from adageovln.cli.common import Command, parse_size
from adageovln.constants import DEFAULT_CAMERA_PRESET


def _memory_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="vggt-1b", help="geometry preset (vggt-1b, small, tiny)")
    parser.add_argument("--size", type=parse_size, default=(518, 392), help="frame WIDTHxHEIGHT (multiples of the patch size)")
    parser.add_argument("--steps", type=int, default=100, help="episode length in frames")
    parser.add_argument("--strategies", nargs="+", default=None, help="retention policy names (default: the paper's comparison)")
    parser.add_argument("--budget", default=None, help="override every budgeted policy's budget: 600K/800K/900K/1.2M or a token count")
    parser.add_argument("--profile", default=None, help="layer-budget profile: ghost-vggt-1b, uniform or a JSON file")
    parser.add_argument("--dtype", choices=("bf16", "fp16", "fp32"), default="bf16")
    parser.add_argument("--json", action="store_true", help="print machine-readable JSON")


def _memory_run(args: argparse.Namespace) -> int:
    from adageovln.geometry import VGGTConfig
    from adageovln.memory import MB
    from adageovln.memory.sizing import DEFAULT_STRATEGIES, memory_table

    config = VGGTConfig.preset(args.preset)
    width, height = args.size
    if width % config.patch_size or height % config.patch_size:
        raise SystemExit(f"--size {width}x{height}: both sides must be multiples of the patch size {config.patch_size}")
    layout = config.token_layout(width, height)
    shape = config.kv_shape({"bf16": 2, "fp16": 2, "fp32": 4}[args.dtype])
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
    parser.add_argument("--camera-preset", default=DEFAULT_CAMERA_PRESET, help="with --world: camera preset rendered before resizing")
    parser.add_argument("--size", type=parse_size, default=(518, 392), help="frame WIDTHxHEIGHT the frames are resized to")
    parser.add_argument("--max-frames", type=int, default=60, help="frames per sequence (GHOST: 60)")
    parser.add_argument("--cosine", choices=("per_channel", "per_token"), default="per_channel",
                        help="per_channel: GHOST's code (default); per_token: cosine of each token's vectors")
    parser.add_argument("--name", default=None, help="profile name (default: the output file's stem)")
    parser.add_argument("--out", required=True, help="where to write the profile JSON")


def _calibrate_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from adageovln.geometry import VGGT
    from adageovln.geometry.calibration import calibrate_gfm, image_sequences, load_rgb

    model = VGGT.from_pretrained(args.checkpoint) if args.checkpoint else VGGT.from_preset(args.preset)
    model.eval()
    width, height = args.size
    weights = args.checkpoint or "random " + args.preset
    if args.world:
        from adageovln.envs.world.oracle import oracle_frames

        sequences = oracle_frames(args.world, args.dataset, args.split, args.episodes, args.max_frames, args.camera_preset)
        source = f"{weights} on {args.episodes} oracle rollouts of {args.world} {args.dataset}/{args.split} at {width}x{height}"
    else:
        listed = image_sequences(args.images)
        sequences = (load_rgb(s) for s in listed)
        source = f"{weights} on {len(listed)} sequences from {args.images} at {width}x{height}"
    name = args.name or Path(args.out).stem
    profile, cosines = calibrate_gfm(model, sequences, (height, width), name, args.cosine, args.max_frames, source=source)
    profile.save(args.out)
    print(f"{'layer':>5} {'per_token':>10} {'per_channel':>12} {'rho':>8}")
    for g, rho in enumerate(profile.proportions):
        print(f"{g:>5} {cosines.per_token[g]:>10.4f} {cosines.per_channel[g]:>12.4f} {rho:>8.4f}")
    print(f"wrote {args.out} ({args.cosine} cosine, {cosines.frames} frames)")
    return 0


COMMANDS: list[Command] = [
    ("memory", "predicted GFM-KV bytes of each retention strategy (size your GPU)", _memory_args, _memory_run),
    ("calibrate-budget", "derive per-layer budget proportions from a GFM (GHOST's cosine rule)", _calibrate_args, _calibrate_run),
]
