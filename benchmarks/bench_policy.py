"""Per-step latency of the streaming AdaGeoVLN agent, split into GFM / retention / VLM, and the
VLM-side cost of re-encoding the history frames every step versus reusing what does not change.

For each preset the agent runs one stream of synthetic observations twice, on the same weights:
`reuse` (each frame's ViT embedding and fusion Δ cached per frame, the instruction prefix's KV and
recurrent state computed once per episode) and `re-encode` (every prompt frame through the ViT and
the fusion, and the whole prompt through the decoder, every step, as JanusVLN does). Both must give
the same actions; the table says whether they did. The two agents run in lockstep (step t of
one, then step t of the other) so that the machine's noise falls on both alike.

- `tiny`, `small`: `--steps` steps (default 100), random weights, float32.
- `full`: Qwen3.5-4B + VGGT-1B dimensions, random weights, bf16, `--full-steps` steps (default 3;
  about 11 GB of RAM). Skip with `--skip-full`.

    python benchmarks/bench_policy.py
    python benchmarks/bench_policy.py --presets tiny --steps 30 --skip-full --retention start_recent

Writes benchmarks/results/policy.json (rows are appended as each run finishes).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from adageovln.memory import MB
from adageovln.policy import AdaGeoVLNPolicy, Agent

INSTRUCTION = "Walk out of the bedroom, turn left into the hallway and stop next to the kitchen table."


def observations(n: int, height: int = 480, width: int = 640, seed: int = 0) -> list[np.ndarray]:
    """Smoothly drifting synthetic RGB frames, uint8 [H, W, 3]."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(height // 8, width // 8, 3)).astype(np.float32)
    frames = []
    for t in range(n):
        shifted = np.roll(base, shift=t, axis=1) + rng.normal(0, 8, size=base.shape)
        frames.append(np.clip(np.kron(shifted, np.ones((8, 8, 1))), 0, 255).astype(np.uint8))
    return frames


def build(preset: str, dtype: str) -> AdaGeoVLNPolicy:
    torch.manual_seed(0)
    if preset == "full":
        from adageovln.geometry import VGGT

        gfm = VGGT.random("vggt-1b", torch.bfloat16)
        return AdaGeoVLNPolicy.from_preset("full", gfm=gfm, dtype=dtype, fusion={"scale_init": 1.0})
    return AdaGeoVLNPolicy.from_preset(preset, dtype=dtype, fusion={"scale_init": 1.0})


def summarise(agent: Agent, reset_s: float, reuse: bool) -> dict:
    stats = agent.stats
    gfm = [s.latency_gfm_s for s in stats]
    ret = [s.latency_retention_s for s in stats]
    vlm = [s.latency_vlm_s for s in stats]
    total = [a + b + c for a, b, c in zip(gfm, ret, vlm)]
    tail = stats[min(len(stats) - 1, agent.processor.config.num_history) :]  # steps with a full history
    return {
        "mode": "reuse" if reuse else "re-encode",
        "steps": len(stats),
        "reset_s": reset_s,
        "gfm_ms": 1e3 * statistics.mean(gfm),
        "retention_ms": 1e3 * statistics.mean(ret),
        "vlm_ms": 1e3 * statistics.mean(vlm),
        "vlm_full_history_ms": 1e3 * statistics.mean(s.latency_vlm_s for s in tail),
        "step_ms": 1e3 * statistics.mean(total),
        "step_p50_ms": 1e3 * statistics.median(total),
        "kv_mb_final": stats[-1].kv_bytes / MB,
        "prompt_tokens_final": stats[-1].prompt_tokens,
        "per_step": [s.to_dict() for s in stats],
        "first_logits": [d.first_logits.tolist() for d in agent.decisions],
    }


def run_pair(policy, retention: str, retention_kwargs: dict, frames) -> list[dict]:
    """Both modes in lockstep (reuse step t, then re-encode step t), so machine noise hits both alike."""
    agents = [Agent(policy, retention, retention_kwargs, reuse_history=reuse) for reuse in (True, False)]
    resets = []
    for agent in agents:
        start = time.perf_counter()
        agent.reset(INSTRUCTION)
        resets.append(time.perf_counter() - start)
    for rgb in frames:
        for agent in agents:
            agent.act(rgb)
    return [summarise(agent, r, reuse) for agent, r, reuse in zip(agents, resets, (True, False))]


def print_row(preset: str, row: dict) -> None:
    print(
        f"{preset:6s} {row['mode']:9s} {row['steps']:5d} {row['gfm_ms']:9.1f} {row['retention_ms']:9.2f} "
        f"{row['vlm_ms']:9.1f} {row['vlm_full_history_ms']:11.1f} {row['step_ms']:9.1f} {row['step_p50_ms']:9.1f} "
        f"{row['kv_mb_final']:9.2f} {row['prompt_tokens_final']:7d}",
        flush=True,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="*", default=["tiny", "small"], choices=["tiny", "small"])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--full-steps", type=int, default=3)
    parser.add_argument("--skip-full", action="store_true")
    parser.add_argument("--retention", default="full")
    parser.add_argument("--retention-kwargs", default="{}", help="JSON dict passed to build_retention")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/policy.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    retention_kwargs = json.loads(args.retention_kwargs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "threads": args.threads,
        "retention": args.retention,
        "retention_kwargs": retention_kwargs,
        "instruction": INSTRUCTION,
        "rows": [],
    }
    print(f"retention {args.retention} {retention_kwargs}, {args.threads} threads; latencies are means per step (ms)")
    header = (
        f"{'preset':6s} {'mode':9s} {'steps':>5s} {'GFM':>9s} {'retention':>9s} {'VLM':>9s} {'VLM N=full':>11s} "
        f"{'step':>9s} {'step p50':>9s} {'KV MB':>9s} {'tokens':>7s}"
    )
    print(header)
    plan = [(p, args.steps, "float32") for p in args.presets]
    if not args.skip_full:
        plan.append(("full", args.full_steps, "bfloat16"))
    for preset, steps, dtype in plan:
        started = time.perf_counter()
        policy = build(preset, dtype).eval()
        build_s = time.perf_counter() - started
        frames = observations(steps)
        pair = run_pair(policy, args.retention, retention_kwargs, frames)
        for row in pair:
            row.update(preset=preset, dtype=dtype, build_s=build_s)
            print_row(preset, row)
            report["rows"].append(row)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
        reuse_row, encode_row = pair
        same = [r["actions"] for r in reuse_row["per_step"]] == [r["actions"] for r in encode_row["per_step"]]
        diff = float(np.abs(np.array(reuse_row["first_logits"]) - np.array(encode_row["first_logits"])).max())
        ratio = encode_row["vlm_ms"] / reuse_row["vlm_ms"]
        ratio_full = encode_row["vlm_full_history_ms"] / reuse_row["vlm_full_history_ms"]
        print(
            f"{preset:6s} VLM re-encode / reuse: {ratio:.2f}x over all steps, {ratio_full:.2f}x at full history; "
            f"same actions: {same}; max |Δ action logit| {diff:.2e}",
            flush=True,
        )
        report.setdefault("ratios", {})[preset] = {
            "vlm_reencode_over_reuse": ratio,
            "vlm_reencode_over_reuse_full_history": ratio_full,
            "same_actions": same,
            "max_abs_first_logit_diff": diff,
        }
        args.out.write_text(json.dumps(report, indent=1) + "\n")
        del policy
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
