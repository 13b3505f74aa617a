"""Streaming step latency, peak RSS and KV bytes of the VGGT-1B architecture on this machine.

For each frame size and each history of N cached frames, the memory is filled with N frames of
random K/V (latency does not depend on the values) and `GeometryStream.step` is timed with the
policy's outputs (depths 11/17/23 + depth and point heads), and the aggregator alone, in the
compute dtype of this machine (`--dtype auto`: bf16 only with AMX / AVX512-BF16, else fp32; see
`adageovln.compute`). The measured matmul rate of that dtype (4096³, interleaved before and after
each size) gives the achieved fraction of peak for the aggregator, whose FLOPs are counted analytically (matmul/conv work only, as in the
team's anchor-timing note). Upstream's anchor timings are printed alongside for reference.

    python benchmarks/bench_geometry.py                    # 518×392 and 224×168, N = 0, 8, 24, 48
    python benchmarks/bench_geometry.py --sizes 224x168 --history 0 8 --reps 2

Writes benchmarks/results/geometry.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from adageovln.compute import DTYPE_CHOICES, compute_dtype, dtype_name, format_machine, machine_report
from adageovln.geometry import VGGT, GeometryStream, VGGTConfig
from adageovln.memory import MB

ANCHORS = {  # notes/anchor_timings.md: upstream on this machine kind, random weights, 518×392
    "vggt_aggregator_bf16_s": 2.277,
    "vggt_aggregator_bf16_peak_fraction": 0.549,
    "streamvggt_step_s": {0: 4.626, 8: 8.163, 24: 15.192, 48: 33.379},
}


def matmul_gflops(dtype: torch.dtype, reps: int = 4, n: int = 4096) -> float:
    a = torch.randn(n, n, dtype=dtype)
    b = torch.randn(n, n, dtype=dtype)
    a @ b
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - start)
    return 2 * n**3 / statistics.median(times) / 1e9


def aggregator_gflop(config: VGGTConfig, tokens: int, cached_tokens: int) -> float:
    """Matmul + conv GFLOP of one aggregator step (a multiply-add = 2 FLOPs)."""
    d, p = config.embed_dim, tokens
    linear = 2 * (3 + 1 + 2 * config.mlp_ratio) * p * d * d  # qkv, proj, fc1, fc2
    attention_self = 4 * p * p * d
    patches = p - config.num_special_tokens
    conv = 2 * patches * 3 * config.patch_size**2 * d
    dd = config.dino.embed_dim
    dino_p = patches + 1 + config.dino.num_register_tokens
    dino = config.dino.depth * (2 * (4 + 2 * config.dino.mlp_ratio) * dino_p * dd * dd + 4 * dino_p * dino_p * dd)
    frame = config.depth * (linear + attention_self)
    global_ = config.depth * (linear + 4 * p * (cached_tokens + p) * d)
    return (conv + dino + frame + global_) / 1e9


def rss_now() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def reset_peak_rss() -> None:
    try:
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass


def peak_rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    return 0


def fill_history(stream: GeometryStream, frames: int, tokens: int) -> None:
    """Put `frames` frames of random K/V into every layer (frame indices 0..frames-1); buffers
    are rebuilt at exactly that size so an emptied stream gives its memory back."""
    memory = stream.memory
    cfg = stream.model.config
    generator = torch.Generator().manual_seed(1)
    k = torch.randn(cfg.num_heads, tokens, cfg.head_dim, generator=generator).to(memory.layers[0].dtype)
    for i, old in enumerate(memory.layers):
        layer = memory.layers[i] = type(old)(old.num_heads, old.head_dim, old.dtype, old.device)
        layer.reserve((frames + 1) * tokens)
        for f in range(frames):
            layer.append(k, k, memory.layout.frame_ids(f))
    memory.frames_seen = frames


def time_step(stream: GeometryStream, frame: torch.Tensor, history: int, reps: int) -> tuple[list[float], int]:
    """Median-able step times at exactly `history` cached frames; returns (seconds, KV bytes added)."""
    p = stream.memory.layout.tokens_per_frame
    times, added = [], 0
    for _ in range(reps + 1):
        before = stream.memory.nbytes
        start = time.perf_counter()
        stream.step(frame)
        times.append(time.perf_counter() - start)
        added = stream.memory.nbytes - before
        for layer in stream.memory.layers:  # drop the new frame again: a prefix keep, no copy
            layer.keep(torch.arange(history * p))
        stream.memory.frames_seen = history
    return times[1:], added  # the first rep is a warm-up


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="vggt-1b")
    parser.add_argument("--sizes", nargs="+", default=["518x392", "224x168"], help="WxH, multiples of 14")
    parser.add_argument("--history", nargs="+", type=int, default=[0, 8, 24, 48])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--dtype", choices=DTYPE_CHOICES, default="auto")
    parser.add_argument("--out", default="benchmarks/results/geometry.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    dtype = compute_dtype("cpu", args.dtype)

    config = VGGTConfig.preset(args.preset)
    rss_before = rss_now()
    model = VGGT.random(config, dtype)
    weights_rss = rss_now() - rss_before
    bytes_per_el = dtype.itemsize
    rows = []
    for size in args.sizes:
        width, height = (int(v) for v in size.lower().split("x"))
        frame = torch.rand(3, height, width, generator=torch.Generator().manual_seed(0))
        grid_h, grid_w = height // config.patch_size, width // config.patch_size
        tokens = config.num_special_tokens + grid_h * grid_w
        peak_before = matmul_gflops(dtype)
        policy_stream = GeometryStream(model, depths=(11, 17, 23), heads=("depth", "point"))
        bare_stream = GeometryStream(model, depths=(), heads=())
        policy_stream.step(frame)
        bare_stream.step(frame)
        for history in args.history:
            # one stream holds a history at a time, so the peak RSS is that of one configuration
            fill_history(policy_stream, history, tokens)
            reset_peak_rss()
            step_times, added = time_step(policy_stream, frame, history, args.reps)
            step_peak = peak_rss()
            fill_history(policy_stream, 0, tokens)
            fill_history(bare_stream, history, tokens)
            agg_times, _ = time_step(bare_stream, frame, history, args.reps)
            fill_history(bare_stream, 0, tokens)
            rows.append(
                {
                    "size": f"{width}x{height}",
                    "tokens_per_frame": tokens,
                    "history_frames": history,
                    "step_s": statistics.median(step_times),
                    "step_s_all": step_times,
                    "aggregator_s": statistics.median(agg_times),
                    "aggregator_s_all": agg_times,
                    "aggregator_gflop": aggregator_gflop(config, tokens, history * tokens),
                    "kv_bytes_per_frame_measured": added,
                    "kv_bytes_per_frame_formula": config.depth * tokens * 2 * config.embed_dim * bytes_per_el,
                    "kv_history_bytes": history * added,
                    "peak_rss_bytes": step_peak,
                    "rss_bytes": rss_now(),
                }
            )
            print(f"  {size} N={history}: step {rows[-1]['step_s']:.3f}s aggregator {rows[-1]['aggregator_s']:.3f}s", flush=True)
        peak_after = matmul_gflops(dtype)
        peak = statistics.median([peak_before, peak_after])
        for row in rows:
            if row["size"] == f"{width}x{height}":
                row["matmul_gflops"] = peak
                row["matmul_gflops_before_after"] = [peak_before, peak_after]
                row["aggregator_gflops_achieved"] = row["aggregator_gflop"] / row["aggregator_s"]
                row["aggregator_peak_fraction"] = row["aggregator_gflops_achieved"] / peak
        del policy_stream, bare_stream

    print()
    header = (
        f"{'size':>8} {'N':>3} {'step s':>7} {'agg s':>7} {'agg GF/s':>8} {'% peak':>6} "
        f"{'upstream step s':>15} {'KV B/frame':>11} {'formula':>11} {'KV MB hist':>10} {'peak RSS GB':>11}"
    )
    print(f"{args.preset} in {dtype_name(dtype)}; % peak = aggregator GFLOP/s over the {dtype_name(dtype)} matmul rate of this run")
    print(header)
    print("-" * len(header))
    for row in rows:
        upstream = ANCHORS["streamvggt_step_s"].get(row["history_frames"]) if row["size"] == "518x392" else None
        print(
            f"{row['size']:>8} {row['history_frames']:>3} {row['step_s']:>7.3f} {row['aggregator_s']:>7.3f} "
            f"{row['aggregator_gflops_achieved']:>8.0f} {100 * row['aggregator_peak_fraction']:>5.1f}% "
            f"{(f'{upstream:.2f}' if upstream else '-'):>15} {row['kv_bytes_per_frame_measured']:>11,} "
            f"{row['kv_bytes_per_frame_formula']:>11,} {row['kv_history_bytes'] / MB:>10.1f} "
            f"{row['peak_rss_bytes'] / 1e9:>11.2f}"
        )
    print(
        f"\nupstream anchors (notes/anchor_timings.md, same machine kind): VGGT-1B aggregator bf16 "
        f"{ANCHORS['vggt_aggregator_bf16_s']} s = {100 * ANCHORS['vggt_aggregator_bf16_peak_fraction']:.1f}% of peak; "
        "StreamVGGT step = aggregator + depth + point heads."
    )
    result = {
        "preset": args.preset,
        "dtype": dtype_name(dtype),
        "machine": machine,
        "threads": args.threads,
        "torch": torch.__version__,
        "platform": platform.platform(),
        "weights_rss_bytes": weights_rss,
        "anchors": ANCHORS,
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
