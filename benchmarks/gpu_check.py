"""The prepared GPU check (Table IV's columns): the streaming agent at the paper's dimensions.

Qwen3.5-4B + VGGT-1B dimensions with random weights (`--preset full`), in the device's compute
dtype (bf16 on a GPU that has it). For each retention strategy
(navigation 900K, start+recent 8+48, full by default) the real `Agent` streams `--frames` camera
frames (default 100) of one episode, and the check records per step the time of each component
(GFM step, retention, VLM), the retained GFM-KV bytes, and over the stream
`torch.cuda.max_memory_allocated` (Table IV's Alloc.; reset before each strategy, weights
included, and the weights' own allocation alongside). JSON is rewritten after every strategy, so
a run cut short keeps what it measured.

GFM input size: the fusion groups GFM patches 2×2, so the GFM grid must have even sides; the
full preset's VLM image 448×576 gives a 392×504 GFM input (28×36 patches, 1013 tokens per frame),
the nearest to 518×392 (28×37: odd) that fusion allows; the budgets scale with tokens per frame
(`adageovln.memory.budgets`).

    python benchmarks/gpu_check.py                                   # on a GPU: ~5 minutes on an H100-class card
    python benchmarks/gpu_check.py --preset tiny --device cpu --frames 8 --budget 2016   # the CPU smoke run of the tests

Needs the `policy` extra (transformers); with the `gpu` extra (flash-linear-attention,
causal-conv1d) Qwen3.5's Gated-DeltaNet layers use their fast kernels (reported in the JSON).
Writes benchmarks/results/gpu_check.json.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from adageovln.compute import DTYPE_CHOICES, DTYPE_NAMES, compute_dtype, dtype_name, format_machine, machine_report
from adageovln.geometry import VGGT
from adageovln.memory import MB
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.policy.modeling import PRESET_GFM

INSTRUCTION = "Walk out of the bedroom, turn left into the hallway and stop next to the kitchen table."
STRATEGIES = ("navigation", "start_recent_8+48", "full")
FAST_KERNELS = {"fla": "flash-linear-attention", "causal_conv1d": "causal-conv1d"}


def build_policy(preset: str, dtype: torch.dtype, device: torch.device) -> AdaGeoVLNPolicy:
    """Random policy of `preset` in `dtype` on `device`: the GFM built there directly, the VLM and
    fusion built on the CPU in `dtype` and moved."""
    torch.manual_seed(0)
    gfm = VGGT.random(PRESET_GFM[preset], dtype, device=str(device))
    policy = AdaGeoVLNPolicy.from_preset(preset, gfm=gfm, dtype=DTYPE_NAMES[dtype_name(dtype)], fusion={"scale_init": 1.0})
    return policy.to(device).eval()


def observations(frames: int, height: int, width: int) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8) for _ in range(frames)]


def _ms(values: list[float]) -> dict[str, float]:
    return {"mean": 1000 * statistics.fmean(values), "p50": 1000 * statistics.median(values),
            "first": 1000 * values[0], "last": 1000 * values[-1]}


def run_strategy(policy: AdaGeoVLNPolicy, name: str, kwargs: dict, frames: list[np.ndarray], device: torch.device) -> dict:
    """One episode of `frames` under retention `name`: per-component times, KV bytes, peak allocation."""
    cuda = device.type == "cuda"
    agent = Agent(policy, name, kwargs)
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
    agent.reset(INSTRUCTION)
    started = time.perf_counter()
    for rgb in frames:
        agent.act(rgb)
    wall = time.perf_counter() - started
    stats = agent.stats
    kv = [s.kv_bytes for s in stats]
    row = {
        "strategy": name,
        "retention_kwargs": {k: v for k, v in kwargs.items() if k != "relevance_encoder"},
        "frames": len(stats),
        "gfm_ms": _ms([s.latency_gfm_s for s in stats]),
        "retention_ms": _ms([s.latency_retention_s for s in stats]),
        "vlm_ms": _ms([s.latency_vlm_s for s in stats]),
        "step_ms": _ms([s.latency_gfm_s + s.latency_retention_s + s.latency_vlm_s for s in stats]),
        "steps_per_s": len(stats) / wall,
        "gfm_kv_mb": {"mean": statistics.fmean(kv) / MB, "peak": max(kv) / MB, "final": kv[-1] / MB},
        "max_memory_allocated_bytes": torch.cuda.max_memory_allocated(device) if cuda else None,
        "allocated_before_bytes": before if cuda else None,
    }
    del agent
    gc.collect()
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="full", choices=["tiny", "small", "full"])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", choices=DTYPE_CHOICES, default="auto")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--camera", default="480x640", help="HxW of the camera frames (the processor resizes them)")
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES))
    parser.add_argument("--budget", type=int, help="navigation's total budget in layer-tokens (default: its 900K preset, scaled)")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", default="benchmarks/results/gpu_check.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("gpu_check: --device cuda but CUDA is not available; use --device cpu (with --preset tiny)")
    dtype = compute_dtype(device, args.dtype)
    machine = machine_report(rates=device.type == "cpu")
    print("cpu:", format_machine(machine), flush=True)
    report = {
        "preset": args.preset, "device": str(device), "dtype": dtype_name(dtype), "frames": args.frames, "machine": machine,
        "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None, "torch": torch.__version__,
        "fast_kernels": {dist: importlib.util.find_spec(module) is not None for module, dist in FAST_KERNELS.items()},
        "complete": False, "strategies": [],
    }
    print(f"{args.preset} on {report['gpu'] or device} in {dtype_name(dtype)}; fast Gated-DeltaNet kernels: {report['fast_kernels']}",
          flush=True)
    started = time.perf_counter()
    policy = build_policy(args.preset, dtype, device)
    report["build_s"] = time.perf_counter() - started
    pc = policy.processor.config
    report["gfm_image_size"] = list(pc.gfm_image_size)
    report["tokens_per_frame"] = policy.gfm.config.num_special_tokens + (pc.gfm_image_size[0] // 14) * (pc.gfm_image_size[1] // 14)
    if device.type == "cuda":
        report["weights_allocated_bytes"] = torch.cuda.memory_allocated(device)
    height, width = (int(v) for v in args.camera.lower().split("x"))
    frames = observations(args.frames, height, width)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for name in args.strategies:
        kwargs = {"budgets": args.budget} if args.budget is not None and name.startswith("navigation") else {}
        print(f"{name}: {args.frames} frames ...", flush=True)
        report["strategies"].append(run_strategy(policy, name, kwargs, frames, device))
        out.write_text(json.dumps(report, indent=2) + "\n")
    report["complete"] = True
    report["total_s"] = time.perf_counter() - started
    out.write_text(json.dumps(report, indent=2) + "\n")

    header = (f"{'strategy':<20} {'GFM ms':>8} {'ret. ms':>8} {'VLM ms':>8} {'step ms':>8} {'last step':>9} {'steps/s':>7} "
              f"{'KV mean MB':>10} {'KV peak MB':>10} {'Alloc. GB':>9}")
    print(f"\n{args.frames}-frame stream, GFM {pc.gfm_image_size[1]}x{pc.gfm_image_size[0]} ({report['tokens_per_frame']} tokens/frame), "
          f"times are means per step")
    print(header)
    print("-" * len(header))
    for r in report["strategies"]:
        alloc = r["max_memory_allocated_bytes"]
        print(f"{r['strategy']:<20} {r['gfm_ms']['mean']:>8.1f} {r['retention_ms']['mean']:>8.2f} {r['vlm_ms']['mean']:>8.1f} "
              f"{r['step_ms']['mean']:>8.1f} {r['step_ms']['last']:>9.1f} {r['steps_per_s']:>7.2f} {r['gfm_kv_mb']['mean']:>10.1f} "
              f"{r['gfm_kv_mb']['peak']:>10.1f} {(f'{alloc / 1e9:.2f}' if alloc is not None else '-'):>9}")
    print(f"total {report['total_s']:.0f} s; wrote {out}")


if __name__ == "__main__":
    main()
