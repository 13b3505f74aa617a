"""Training throughput on this CPU: policy SFT with and without cached GFM features (fp32 and
bf16 autocast), per-step samples against dialogue windows (every turn's action supervised in one
pass; chat and compact turns, one action per turn or k = 4 as StreamVLN), and geometry
pretraining, for the small (or tiny) presets. A label is one supervised action.

Synthetic trajectories (random frames, box-room depth) are written to a temporary folder. Every
configuration runs `--steps` optimizer steps after one warm-up step, interleaved round-robin (one
step of each configuration in turn) so that the machine's noise falls on all alike; the table
reports samples per second and the ratio to the cached fp32 SFT run.

    python benchmarks/bench_training.py                 # small presets
    python benchmarks/bench_training.py --preset tiny --steps 3

Writes benchmarks/results/training.json.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import platform
import tempfile
import time
from pathlib import Path

import torch

from adageovln.compute import format_machine, machine_report
from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import Trajectories
from adageovln.training.feature_cache import FeatureCacheConfig, build_feature_cache
from adageovln.training.loop import build_optimizer
from adageovln.training.pretrain_geometry import GeometryTask, geometry_preset
from adageovln.training.sft import SFTTask, sft_preset


class Runner:
    """One configuration: a task, its optimizer and a running sample position."""

    def __init__(self, name: str, task, batch: int, bf16: bool = False) -> None:
        self.name, self.task, self.batch, self.bf16 = name, task, batch, bf16
        self.optimizer = build_optimizer([p for p in task.model.parameters() if p.requires_grad], sft_preset("small").optim)
        self.position = 0
        self.seconds: list[float] = []
        self.labels = 0

    def step(self) -> float:
        n = self.task.num_samples()
        positions = list(range(self.position, self.position + self.batch))
        indices = [p % n for p in positions]
        self.position += self.batch
        if hasattr(self.task, "samples") and hasattr(self.task.samples, "turns"):
            self.labels += sum(len(turn) for i in indices for turn in self.task.samples.turns(self.task.index[i]))
        started = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            loss, _ = self.task.micro_loss(self.task.model, indices, positions)
        (loss / self.task.units(indices, positions)).backward()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", choices=("small", "tiny"))
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4, help="samples (SFT) / clips (GFM) per step")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--window-turns", type=int, default=16, help="turns per dialogue window")
    parser.add_argument("--skip-uncached", action="store_true", help="skip SFT with features streamed per sample (slow)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    torch.manual_seed(0)
    size = 128 if args.preset == "small" else 64
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        write_synthetic(root, num_trajectories=4, frames=24, size=size * 2 if args.preset == "small" else size)
        sft = sft_preset(args.preset)
        sft.data = str(root)
        cached_task = SFTTask(sft)
        policy = cached_task.policy
        cache_config = FeatureCacheConfig(depths=policy.fusion.config.depths, image_size=policy.processor.config.gfm_image_size)
        started = time.perf_counter()
        sft.cache = str(Path(tmp) / "cache")
        build_feature_cache(policy.gfm, Trajectories(root), sft.cache, cache_config, progress=False)
        cache_s = time.perf_counter() - started
        frames = sum(e.num_frames for e in Trajectories(root).entries)
        cached_task = SFTTask(sft, policy=policy)
        dialogue = copy.deepcopy(policy)
        dialogue.processor.config = dataclasses.replace(policy.processor.config, prompt_mode="dialogue",
                                                        window_turns=args.window_turns)
        compact = copy.deepcopy(dialogue)
        compact.processor.config = dataclasses.replace(dialogue.processor.config, turn_style="compact")
        chunks = copy.deepcopy(dialogue)  # StreamVLN's turns: 4 actions each, half as many turns per window
        chunk_turns = max(1, args.window_turns // 2)
        chunks.processor.config = dataclasses.replace(dialogue.processor.config, window_turns=chunk_turns,
                                                      actions_per_call=4)
        runners = [Runner("sft cached fp32", cached_task, args.batch),
                   Runner("sft cached bf16", cached_task, args.batch, bf16=True),
                   Runner(f"dialogue W={args.window_turns} fp32", SFTTask(sft, policy=dialogue), args.batch),
                   Runner(f"compact W={args.window_turns} fp32", SFTTask(sft, policy=compact), args.batch),
                   Runner(f"dialogue W={chunk_turns} k=4 fp32", SFTTask(sft, policy=chunks), args.batch)]
        if not args.skip_uncached:
            sft.cache = None
            runners.append(Runner("sft streamed fp32", SFTTask(sft, policy=policy), args.batch))
        geo = geometry_preset(args.preset)
        geo.data = str(root)
        runners.append(Runner("gfm pretrain fp32", GeometryTask(geo), max(1, args.batch // 2)))
        for r in runners:
            r.step()  # warm-up
            r.labels = 0
        for _ in range(args.steps):
            for r in runners:
                r.seconds.append(r.step())
    base = runners[0].labels / sum(runners[0].seconds)
    rows = []
    capability = machine["cpu_capability"]
    print(f"{args.preset} presets, {args.threads} thread(s), CPU capability {capability}, {args.steps} steps each "
          f"(interleaved); feature cache built at {frames / cache_s:.1f} frames/s")
    print(f"{'configuration':<22} {'batch':>5} {'s/step':>8} {'samples/s':>10} {'labels/s':>9} {'labels/s vs cached':>19}")
    for r in runners:
        rate = r.batch * len(r.seconds) / sum(r.seconds)
        labels = r.labels / sum(r.seconds) if r.labels else None
        rows.append({"name": r.name, "batch": r.batch, "seconds_per_step": sum(r.seconds) / len(r.seconds),
                     "samples_per_s": rate, "labels_per_s": labels})
        shown = f"{labels:>9.2f} {labels / base:>18.2f}x" if labels else f"{'-':>9} {'-':>19}"
        print(f"{r.name:<22} {r.batch:>5} {sum(r.seconds) / len(r.seconds):>8.2f} {rate:>10.2f} {shown}")
    out = Path(__file__).resolve().parent / "results"
    out.mkdir(exist_ok=True)
    (out / "training.json").write_text(json.dumps({
        "preset": args.preset, "threads": args.threads, "cpu_capability": capability, "compute": machine, "window_turns": args.window_turns, "steps": args.steps, "cache_frames_per_s": frames / cache_s,
        "machine": platform.processor() or platform.machine(), "torch": torch.__version__, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
