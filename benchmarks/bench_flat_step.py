"""Bounded memory ⇒ flat step time: the streaming GFM step over a long stream, navigation 900K vs full.

Two `GeometryStream`s of the same random GFM (default: the `small` preset at 224×168, 12×16 patches,
197 tokens per frame, in the machine's compute dtype) run one stream of random frames in lockstep
(frame t of one, then frame t of the other, so the machine's noise falls on both alike): one with
navigation retention at its 900K preset (scaled to the frame's tokens, `adageovln.memory.budgets`)
and a Φ₁₁-shaped relevance encoder of the real layout (random weights), one with full retention.
The step time (aggregator + the heads retention reads + retention) is the median over a window of
frames around frame `--early` (40) and at the end of the stream (`--frames`, 300); the target is
late / early ≤ 1.1 under the bounded budget, while full retention grows with the cached frames.

    python benchmarks/bench_flat_step.py                          # small GFM, 224x168, 300 frames
    python benchmarks/bench_flat_step.py --preset tiny --frames 120 --early 40 --window 5

Writes benchmarks/results/flat_step.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from bench_retention import RelevanceEncoder  # the Φ_11-shaped encoder; this script's folder is on sys.path

from adageovln.compute import DTYPE_CHOICES, compute_dtype, dtype_name, format_machine, machine_report
from adageovln.geometry import VGGT, GeometryStream
from adageovln.memory import MB, build_retention


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", choices=["tiny", "small", "vggt-1b"])
    parser.add_argument("--size", default="224x168", help="WxH, multiples of 14 with an even patch grid")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--early", type=int, default=40, help="the early frame the late step is compared with")
    parser.add_argument("--window", type=int, default=10, help="frames per median window")
    parser.add_argument("--dtype", choices=DTYPE_CHOICES, default="auto")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", default="benchmarks/results/flat_step.json")
    args = parser.parse_args()
    if not args.window <= args.early <= args.frames - args.window:
        raise SystemExit(f"bench_flat_step: need --window <= --early <= --frames - --window, got {args.window}, {args.early}, {args.frames}")
    torch.set_num_threads(args.threads)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    dtype = compute_dtype("cpu", args.dtype)
    width, height = (int(v) for v in args.size.lower().split("x"))
    model = VGGT.random(args.preset, dtype)
    config = model.config
    grid_h, grid_w = height // config.patch_size, width // config.patch_size
    tokens = config.num_special_tokens + grid_h * grid_w
    torch.manual_seed(0)
    encoder = RelevanceEncoder(grid_h, grid_w, 2 * config.embed_dim, 4 * config.embed_dim, 64).to(dtype).eval()
    navigation = build_retention("navigation", relevance_encoder=encoder)
    navigation.reset(torch.nn.functional.normalize(torch.randn(3, 64), dim=1))
    streams = {"navigation 900K": GeometryStream(model, retention=navigation, depths=(), heads=()),
               "full": GeometryStream(model, depths=(), heads=())}
    gen = torch.Generator().manual_seed(1)
    times: dict[str, list[float]] = {name: [] for name in streams}
    kv: dict[str, list[int]] = {name: [] for name in streams}
    for t in range(args.frames):
        frame = torch.rand(3, height, width, generator=gen)
        for name, stream in streams.items():
            start = time.perf_counter()
            step = stream.step(frame)
            times[name].append(time.perf_counter() - start)
            kv[name].append(step.memory_bytes)
        if (t + 1) % 50 == 0:
            print(f"  frame {t + 1}: " + ", ".join(f"{n} {1e3 * times[n][-1]:.1f} ms" for n in streams), flush=True)

    def window(name: str, end: int) -> float:
        return statistics.median(times[name][end - args.window : end])

    rows = []
    for name in streams:
        early, late = window(name, args.early), window(name, args.frames)
        rows.append({"retention": name, "early_step_s": early, "late_step_s": late, "late_over_early": late / early,
                     "kv_mb_early": kv[name][args.early - 1] / MB, "kv_mb_late": kv[name][-1] / MB, "step_s_all": times[name]})
    print(f"\n{args.preset} GFM ({config.depth} layers, {config.embed_dim}-d, {dtype_name(dtype)}) at {width}x{height}, "
          f"{tokens} tokens/frame, {args.frames}-frame stream, {args.threads} threads; medians over {args.window} frames")
    header = f"{'retention':<16} {'step @' + str(args.early):>10} {'step @' + str(args.frames):>10} {'late/early':>10} {'KV MB @' + str(args.early):>11} {'KV MB @' + str(args.frames):>11}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['retention']:<16} {1e3 * r['early_step_s']:>8.1f}ms {1e3 * r['late_step_s']:>8.1f}ms {r['late_over_early']:>9.2f}x "
              f"{r['kv_mb_early']:>11.2f} {r['kv_mb_late']:>11.2f}")
    print("target: late/early <= 1.1 under navigation 900K")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine, "preset": args.preset, "dtype": dtype_name(dtype), "size": [width, height],
                               "tokens_per_frame": tokens, "frames": args.frames, "early": args.early, "window": args.window,
                               "threads": args.threads, "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
