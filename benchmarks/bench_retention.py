"""Selection cost next to the VGGT step, and retained GFM-KV bytes, for every retention strategy.

The `vggt-1b` architecture at 518×392 (1041 tokens per frame), navigation at 900K. A full
VGGT-1B step takes seconds on a CPU, so the run has two parts, measured in one process:

1. VGGT step: `GeometryStream.step` of `VGGT.random("vggt-1b")` in this machine's compute dtype
   (`--dtype auto`: bf16 only with AMX / AVX512-BF16, else fp32) with what the policy reads
   (aggregator depths 11/17/23, depth and point heads), its memory pre-filled with random K/V to
   navigation's steady state at 900K (B_g tokens in layer g), timed over `--step-reps` frames after
   one warm-up; the new frame is dropped again after each rep (a prefix keep, no copy), and
   selection is not part of this time.
2. Selection: each strategy streams `--frames` frames of synthetic full-size K/V (24 layers × 16
   heads × 64 dims, bf16 as in the paper's byte counts, whatever the compute dtype; 1041 tokens per frame, values from a pool of 4 random frames) with
   synthetic evidence of the real shapes. The navigation policies get a real-size relevance encoder
   (RMSNorm(2048) → 2×2 groups → Linear(8192, 4096) → GELU → Linear(4096, 2560), bf16, random
   weights); its time is part of their selection time and is also reported alone. Per step: the
   time of `policy.select` and the exact retained bytes (the policy's meter), checked against the
   accounting prediction. `full` is not materialised (10.2 GB at 100 frames): its bytes are the exact
   prediction and its selection is a no-op (`--predict-only` names such strategies; the accounting
   tests show the prediction equals the running memory for every strategy but `infinite`).

    python benchmarks/bench_retention.py                      # 100 frames, the Table IV strategies
    python benchmarks/bench_retention.py --frames 30 --step-reps 1 --strategies navigation start_recent_8+48

Writes benchmarks/results/retention.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from torch import nn

from adageovln.compute import DTYPE_CHOICES, compute_dtype, dtype_name, format_machine, machine_report
from adageovln.geometry import VGGT, GeometryStream, VGGTConfig
from adageovln.memory import MB, FrameEvidence, FullRetention, KVMemory, KVShape, TokenLayout, build_retention
from adageovln.memory.sizing import predict_steps

STRATEGIES = ("navigation", "ghost", "infinite", "start_recent_8+24", "start_recent_8+48", "full")
# the leave-one-signal-out variants hold the same bytes as `navigation` (same budgets, filled exactly);
# add them with --strategies navigation_wo_instruction navigation_wo_confidence navigation_wo_transition
PAPER_KV_MB = {"navigation": 3475.92, "start_recent_8+24": 3595.53, "start_recent_8+48": 5767.55,
               "ghost": 6758.17, "infinite": 6854.04}  # Table IV, mean GFM-KV MB on R2R-CE episodes


class RelevanceEncoder(nn.Module):
    """Φ_11-shaped encoder: patch tokens [h*w, 2C] → RMSNorm → 2×2 groups [(h//2)(w//2), 8C] → MLP → [G, D]."""

    def __init__(self, grid_h: int, grid_w: int, channels: int, hidden: int, out_dim: int) -> None:
        super().__init__()
        self.grid_h, self.grid_w = grid_h, grid_w
        self.norm = nn.RMSNorm(channels)
        self.mlp = nn.Sequential(nn.Linear(4 * channels, hidden), nn.GELU(), nn.Linear(hidden, out_dim))
        self.seconds: list[float] = []

    @torch.no_grad()
    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        start = time.perf_counter()
        gh, gw = self.grid_h // 2, self.grid_w // 2
        x = self.norm(tokens).reshape(self.grid_h, self.grid_w, -1)[: 2 * gh, : 2 * gw]
        x = x.reshape(gh, 2, gw, 2, -1).permute(0, 2, 1, 3, 4).reshape(gh * gw, -1)
        out = self.mlp(x)
        self.seconds.append(time.perf_counter() - start)
        return out


def navigation_budgets(layout: TokenLayout, num_layers: int) -> tuple[int, ...]:
    return build_retention("navigation", relevance_encoder=abs).budget_spec.resolve(layout.tokens_per_frame, num_layers).per_layer


def time_vggt_step(config: VGGTConfig, width: int, height: int, reps: int, dtype: torch.dtype) -> dict:
    """Part 1: the VGGT step in `dtype` at navigation's 900K steady-state memory."""
    model = VGGT.random(config, dtype)
    frame = torch.rand(3, height, width, generator=torch.Generator().manual_seed(0))
    stream = GeometryStream(model, retention=FullRetention(), depths=(11, 17, 23), heads=("depth", "point"))
    stream.step(frame)
    memory = stream.memory
    layout = memory.layout
    p = layout.tokens_per_frame
    budgets = navigation_budgets(layout, config.depth)
    gen = torch.Generator().manual_seed(1)
    k = torch.randn(config.num_heads, p, config.head_dim, generator=gen).to(dtype)
    frames_needed = 0
    for layer, budget in zip(memory.layers, budgets):
        layer.keep(torch.zeros(0, dtype=torch.int64))
        layer.reserve(budget + p)
        full, rest = divmod(budget, p)
        for f in range(full):
            layer.append(k, k, layout.frame_ids(f))
        if rest:
            layer.append(k[:, :rest], k[:, :rest], layout.frame_ids(full)[:rest])
        frames_needed = max(frames_needed, full + 1)
    memory.frames_seen = frames_needed
    times = []
    for _ in range(reps + 1):
        start = time.perf_counter()
        with torch.no_grad():
            stream.step(frame)
        times.append(time.perf_counter() - start)
        for layer, budget in zip(memory.layers, budgets):
            layer.keep(torch.arange(budget))
        memory.frames_seen = frames_needed
    result = {"step_s": statistics.median(times[1:]), "step_s_all": times[1:], "warmup_s": times[0],
              "cached_tokens_per_layer": list(budgets), "cached_frame_equivalents": sum(budgets) / (p * config.depth)}
    del stream, memory, model
    gc.collect()
    return result


def synthetic_frames(config: VGGTConfig, layout: TokenLayout, width: int, height: int, pool: int = 4):
    gen = torch.Generator().manual_seed(2)
    kv, evidence = [], []
    for i in range(pool):
        shape = (config.num_heads, layout.tokens_per_frame, config.head_dim)
        kv.append((torch.randn(shape, generator=gen).to(torch.bfloat16), torch.randn(shape, generator=gen).to(torch.bfloat16)))
        evidence.append(FrameEvidence(
            frame_index=i,
            features={11: torch.randn(layout.num_patches, 2 * config.embed_dim, generator=gen).to(torch.bfloat16)},
            depth=torch.rand(height, width, generator=gen) + 0.5,
            depth_conf=1.0 + 5.0 * torch.rand(height, width, generator=gen),
            point_conf=1.0 + 5.0 * torch.rand(height, width, generator=gen),
            pose_enc=torch.randn(9, generator=gen),
            patch_embed_tokens=torch.randn(layout.num_patches, config.embed_dim, generator=gen).to(torch.bfloat16),
        ))
    return kv, evidence


def run_strategy(name: str, config: VGGTConfig, layout: TokenLayout, frames: int, pool, encoder: RelevanceEncoder) -> dict:
    """Part 2 for one strategy: stream `frames` synthetic frames, time every selection."""
    kv, evidence = pool
    policy = build_retention(name, relevance_encoder=encoder)
    gen = torch.Generator().manual_seed(3)
    policy.reset(torch.nn.functional.normalize(torch.randn(3, 2560, generator=gen), dim=1))
    memory = KVMemory(layout, config.depth, config.num_heads, config.head_dim, torch.bfloat16)
    p = layout.tokens_per_frame
    spec = getattr(policy, "budget_spec", None)
    if spec is not None:
        memory.reserve([min(b + p, frames * p) for b in spec.resolve(p, config.depth).per_layer])
    elif hasattr(policy, "recent_frames"):
        memory.reserve([min(policy.start_frames + policy.recent_frames + 1, frames) * p] * config.depth)
    encoder.seconds.clear()
    select_s = []
    for t in range(frames):
        k, v = kv[t % len(kv)]
        ids = layout.frame_ids(t)
        for layer in memory.layers:
            layer.append(k, v, ids)
        memory.frames_seen = t + 1
        ev = dataclasses.replace(evidence[t % len(evidence)], frame_index=t)
        start = time.perf_counter()
        policy.select(memory, ev)
        select_s.append(time.perf_counter() - start)
    shape = KVShape(config.depth, config.num_heads, config.head_dim, 2)
    predicted = predict_steps(policy, layout, config.depth, frames)
    measured = [s.retained_bytes for s in policy.meter.steps]
    exact = [s.exact for s in predicted]
    matches = all(m == q.retained_bytes(shape) for m, q, e in zip(measured, predicted, exact) if e)
    bounded = all(m <= q.retained_bytes(shape) for m, q in zip(measured, predicted))
    summary = policy.meter.summary()
    evicting = [t for t, rec in enumerate(policy.meter.steps) if rec.retained_bytes < rec.candidate_bytes]
    evict_s = [select_s[t] for t in evicting]
    spec_total = None if spec is None else spec.resolve(p, config.depth).total
    result = {
        "strategy": name, "materialised": True, "total_budget": spec_total,
        "retained_mean_mb": summary["retained_mean_mb"], "retained_peak_mb": summary["retained_peak_mb"],
        "retained_final_mb": measured[-1] / MB, "candidate_peak_mb": summary["candidate_peak_mb"],
        "retained_bytes_per_step": measured,
        "prediction_exact_steps": sum(exact), "prediction_matches": matches, "within_prediction_bound": bounded,
        "select_s_median": statistics.median(select_s), "select_s_mean": statistics.mean(select_s),
        "select_s_max": max(select_s), "select_s_per_step": select_s,
        "evicting_steps": len(evicting), "select_s_evicting_mean": statistics.mean(evict_s) if evict_s else 0.0,
        "encoder_s_median": statistics.median(encoder.seconds) if encoder.seconds else 0.0,
    }
    del memory, policy
    gc.collect()
    return result


def predicted_only(name: str, config: VGGTConfig, layout: TokenLayout, frames: int) -> dict:
    if name == "infinite":
        raise ValueError("infinite's per-layer split follows the data: materialise it (drop it from --predict-only)")
    policy = build_retention(name, relevance_encoder=abs)
    shape = KVShape(config.depth, config.num_heads, config.head_dim, 2)
    retained = [s.retained_bytes(shape) for s in predict_steps(policy, layout, config.depth, frames)]
    return {"strategy": name, "materialised": False, "total_budget": None,
            "retained_mean_mb": sum(retained) / len(retained) / MB, "retained_peak_mb": max(retained) / MB,
            "retained_final_mb": retained[-1] / MB, "candidate_peak_mb": max(retained) / MB,
            "retained_bytes_per_step": retained, "prediction_matches": True, "within_prediction_bound": True,
            "select_s_median": 0.0, "select_s_mean": 0.0, "select_s_max": 0.0, "encoder_s_median": 0.0,
            "evicting_steps": 0, "select_s_evicting_mean": 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="518x392", help="WxH, multiples of 14")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--step-reps", type=int, default=2)
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES))
    parser.add_argument("--predict-only", nargs="*", default=["full"],
                        help="strategies whose bytes come from the exact accounting prediction instead of a materialised stream")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--dtype", choices=DTYPE_CHOICES, default="auto", help="compute dtype of the VGGT step (part 1)")
    parser.add_argument("--out", default="benchmarks/results/retention.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    dtype = compute_dtype("cpu", args.dtype)
    width, height = (int(v) for v in args.size.lower().split("x"))
    config = VGGTConfig.preset("vggt-1b")
    layout = TokenLayout(config.num_special_tokens, height // config.patch_size, width // config.patch_size)

    started = time.time()
    print(f"part 1: VGGT-1B {dtype_name(dtype)} step at {width}x{height} with navigation's 900K memory ...", flush=True)
    step = time_vggt_step(config, width, height, args.step_reps, dtype)
    print(f"  step {step['step_s']:.2f} s (reps {[f'{s:.2f}' for s in step['step_s_all']]}), "
          f"{step['cached_frame_equivalents']:.1f} frame-equivalents cached per layer", flush=True)

    torch.manual_seed(0)
    encoder = RelevanceEncoder(layout.grid_h, layout.grid_w, 2 * config.embed_dim, 4096, 2560).to(torch.bfloat16).eval()
    pool = synthetic_frames(config, layout, width, height)
    rows = []
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"preset": "vggt-1b", "step_dtype": dtype_name(dtype), "kv_dtype": "bf16", "size": [width, height],
            "frames": args.frames, "threads": args.threads, "machine": machine,
            "processor": platform.processor() or platform.machine(), "vggt_step": step}
    for name in args.strategies:
        print(f"part 2: {name} over {args.frames} frames ...", flush=True)
        rows.append(predicted_only(name, config, layout, args.frames) if name in args.predict_only
                    else run_strategy(name, config, layout, args.frames, pool, encoder))
        r = rows[-1]
        print(f"  select median {1000 * r['select_s_median']:.1f} ms, retained mean {r['retained_mean_mb']:.1f} MB", flush=True)
        out.write_text(json.dumps({**meta, "strategies": rows, "complete": False}, indent=2) + "\n")  # progress

    print("select ms: median over all steps (mean in brackets); evict ms: mean over the steps that evicted, "
          "and % step = evict ms / VGGT step")
    print(f"\nvggt-1b ({dtype_name(dtype)} step, bf16 KV) {width}x{height}, {layout.tokens_per_frame} tokens/frame, {args.frames}-frame stream, "
          f"{args.threads} threads; VGGT step (900K memory) {step['step_s']:.2f} s")
    header = (f"{'strategy':<26} {'budget':>9} {'mean MB':>9} {'peak MB':>9} {'final MB':>9} "
              f"{'select ms':>9} {'(mean)':>7} {'evict ms':>8} {'% step':>7} {'enc ms':>7} {'pred.':>6} {'paper MB':>9}")
    print(header)
    print("-" * len(header))
    for r in rows:
        budget = f"{r['total_budget'] / 1000:.0f}K" if r["total_budget"] else "-"
        pred = "exact" if r["prediction_matches"] and r.get("prediction_exact_steps", args.frames) == args.frames else (
            "bound" if r["within_prediction_bound"] and r["prediction_matches"] else "FAIL")
        paper = PAPER_KV_MB.get(r["strategy"])
        mat = "" if r["materialised"] else "  (predicted, not materialised)"
        print(f"{r['strategy']:<26} {budget:>9} {r['retained_mean_mb']:>9.1f} {r['retained_peak_mb']:>9.1f} "
              f"{r['retained_final_mb']:>9.1f} {1000 * r['select_s_median']:>9.1f} {1000 * r['select_s_mean']:>7.1f} "
              f"{1000 * r['select_s_evicting_mean']:>8.1f} {100 * r['select_s_evicting_mean'] / step['step_s']:>6.2f}% "
              f"{1000 * r['encoder_s_median']:>7.1f} {pred:>6} "
              f"{(f'{paper:.0f}' if paper else '-'):>9}{mat}")
    by_name = {r["strategy"]: r for r in rows}
    comparison = None
    if "navigation" in by_name and "start_recent_8+48" in by_name:
        nav, sr = by_name["navigation"], by_name["start_recent_8+48"]
        comparison = {
            "navigation_900K_mean_mb": nav["retained_mean_mb"], "start_recent_8+48_mean_mb": sr["retained_mean_mb"],
            "mean_reduction": 1 - nav["retained_mean_mb"] / sr["retained_mean_mb"],
            "navigation_900K_peak_mb": nav["retained_peak_mb"], "start_recent_8+48_peak_mb": sr["retained_peak_mb"],
            "peak_reduction": 1 - nav["retained_peak_mb"] / sr["retained_peak_mb"],
            "paper_mean_reduction": 1 - PAPER_KV_MB["navigation"] / PAPER_KV_MB["start_recent_8+48"],
        }
        print(f"\nnavigation 900K vs start_recent 8+48 (same {args.frames}-frame stream): mean KV "
              f"{nav['retained_mean_mb']:.1f} vs {sr['retained_mean_mb']:.1f} MB ({100 * comparison['mean_reduction']:.2f}% less), "
              f"peak {nav['retained_peak_mb']:.1f} vs {sr['retained_peak_mb']:.1f} MB ({100 * comparison['peak_reduction']:.2f}% less); "
              f"paper (R2R-CE episodes): {100 * comparison['paper_mean_reduction']:.2f}% less mean KV")
    print(f"total {time.time() - started:.0f} s")
    out.write_text(json.dumps({**meta, "strategies": rows, "comparison": comparison, "complete": True}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
