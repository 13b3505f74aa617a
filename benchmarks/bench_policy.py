"""Per-step latency of the streaming AdaGeoVLN agent, split into GFM / retention / VLM, and the
VLM-side cost of re-encoding the history frames every step versus reusing what does not change.

For each preset and prompt mode the agent runs one stream of synthetic observations twice, on the
same weights: `reuse` (each frame's ViT embedding and fusion Δ cached per frame, the instruction
prefix's KV and recurrent state computed once per episode; in `dialogue` mode the VLM cache of the
window so far, so a step is one turn) and `re-encode` (every prompt frame through the ViT and the
fusion, and the whole prompt — per-step: instruction + history + current frame, as JanusVLN does;
dialogue: the whole window so far — through the decoder, every step). Both must give the same
actions; the table says whether they did. The two agents run in lockstep (step t of one, then step
t of the other) so that the machine's noise falls on both alike. The last line compares the
per-step VLM latency of the two prompt modes, both with reuse.

- `tiny`, `small`: `--steps` steps (default 100), random weights, float32.
- `full`: Qwen3.5-4B + VGGT-1B dimensions, random weights, in this machine's compute dtype (`--dtype
  auto`: bf16 only with AMX / AVX512-BF16, else fp32), `--full-steps` steps (default 2),
  GFM and VLM timed one after the other (see `full_components`; peak about 10 GB). Skip with
  `--skip-full`.

    python benchmarks/bench_policy.py
    python benchmarks/bench_policy.py --presets tiny --steps 30 --skip-full --retention start_recent
    python benchmarks/bench_policy.py --presets small --prompt-modes dialogue --skip-full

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

from adageovln.compute import DTYPE_CHOICES, DTYPE_NAMES, compute_dtype, dtype_name, format_machine, machine_report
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


def build(preset: str, dtype: str, prompt_mode: str) -> AdaGeoVLNPolicy:
    torch.manual_seed(0)
    return AdaGeoVLNPolicy.from_preset(preset, dtype=dtype, fusion={"scale_init": 1.0},
                                       processor={"prompt_mode": prompt_mode})


def summarise(agent: Agent, reset_s: float, reuse: bool) -> dict:
    stats = agent.stats
    gfm = [s.latency_gfm_s for s in stats]
    ret = [s.latency_retention_s for s in stats]
    vlm = [s.latency_vlm_s for s in stats]
    total = [a + b + c for a, b, c in zip(gfm, ret, vlm)]
    tail = stats[min(len(stats) - 1, agent.processor.config.num_history) :]  # steps with a full history
    return {
        "mode": "reuse" if reuse else "re-encode",
        "prompt_mode": agent.processor.config.prompt_mode,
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


def full_components(steps: int, report: dict, out: Path, dtype: torch.dtype) -> None:
    """Qwen3.5-4B + VGGT-1B dimensions (random, in `dtype`), one component per process phase.

    Both models together need about 12 GB, more than this shared machine reliably has free, so
    the GFM is timed first (VGGT-1B `GeometryStream.step` at the full preset's GFM size, full
    retention), freed, and then the VLM side: each step t builds the real prompt with
    min(t, N) history frames and runs `decide` with reuse (one new ViT frame + Δ, prefix cache)
    and with re-encoding (all prompt frames, whole prompt), on GFM features of the right shape.
    """
    import gc

    from adageovln.geometry import VGGT, GeometryStream
    from adageovln.policy.processor import ProcessorConfig, sample_history

    pc = ProcessorConfig(image_size=(448, 576))
    frames = [torch.rand(3, *pc.gfm_image_size, generator=torch.Generator().manual_seed(t)) for t in range(steps)]
    started = time.perf_counter()
    gfm = VGGT.random("vggt-1b", dtype)
    gfm_build_s = time.perf_counter() - started
    stream = GeometryStream(gfm, depths=(11, 17, 23), heads=())
    gfm_rows = []
    for t, frame in enumerate(frames):
        start = time.perf_counter()
        result = stream.step(frame)
        gfm_rows.append({"step": t, "gfm_s": time.perf_counter() - start, "kv_bytes": result.memory_bytes})
        print(f"full   GFM step {t}: {1e3 * gfm_rows[-1]['gfm_s']:.0f} ms, KV {result.memory_bytes / MB:.1f} MB", flush=True)
    report["full"] = {"gfm_build_s": gfm_build_s, "gfm": gfm_rows}
    out.write_text(json.dumps(report, indent=1) + "\n")
    del gfm, stream
    gc.collect()

    started = time.perf_counter()
    policy = AdaGeoVLNPolicy.from_preset("full", build_gfm=False, dtype=DTYPE_NAMES[dtype_name(dtype)],
                                         fusion={"scale_init": 1.0}).eval()
    report["full"]["vlm_build_s"] = time.perf_counter() - started
    gh, gw = pc.vlm_grid
    g = torch.Generator().manual_seed(0)
    geometry = [{d: torch.randn(1, gh * gw, 2048, generator=g).to(dtype) for d in (11, 17, 23)} for _ in range(steps)]
    rgbs = observations(steps)
    pixels = [policy.processor.preprocess(rgb)[1] for rgb in rgbs]
    prefix = policy.processor.encode_prompt(INSTRUCTION, 0)
    start = time.perf_counter()
    prefix_cache = policy.prefill_prefix(prefix)
    report["full"]["prefix_prefill_s"] = time.perf_counter() - start
    images, deltas, vlm_rows = [], [], []
    with torch.no_grad():
        for t in range(steps):
            history = sample_history(t, policy.processor.config.num_history)
            frames_t = [*history, t]
            prompt = policy.processor.encode_prompt(INSTRUCTION, len(history))
            start = time.perf_counter()
            images.append(policy.encode_images(pixels[t], 1))
            deltas.append(policy.fusion_deltas(geometry[t]))
            reuse = policy.decide(
                prompt,
                torch.cat([images[f] for f in frames_t]),
                {k: torch.cat([deltas[f][k] for f in frames_t]) for k in deltas[0]},
                prefix_cache=prefix_cache,
            )
            reuse_s = time.perf_counter() - start
            start = time.perf_counter()
            encoded = policy.encode_images(torch.cat([pixels[f] for f in frames_t]), len(frames_t))
            fused = policy.fusion_deltas({d: torch.cat([geometry[f][d] for f in frames_t]) for d in (11, 17, 23)})
            again = policy.decide(prompt, encoded, fused)
            encode_s = time.perf_counter() - start
            vlm_rows.append(
                {"step": t, "prompt_tokens": len(prompt), "vlm_reuse_s": reuse_s, "vlm_reencode_s": encode_s,
                 "same_actions": reuse.actions == again.actions}
            )
            print(
                f"full   VLM step {t}: {len(prompt)} tokens, reuse {reuse_s:.1f} s, re-encode {encode_s:.1f} s, "
                f"same actions {reuse.actions == again.actions}",
                flush=True,
            )
            report["full"]["vlm"] = vlm_rows
            out.write_text(json.dumps(report, indent=1) + "\n")


def print_row(preset: str, row: dict) -> None:
    print(
        f"{preset:6s} {row['prompt_mode']:8s} {row['mode']:9s} {row['steps']:5d} {row['gfm_ms']:9.1f} {row['retention_ms']:9.2f} "
        f"{row['vlm_ms']:9.1f} {row['vlm_full_history_ms']:11.1f} {row['step_ms']:9.1f} {row['step_p50_ms']:9.1f} "
        f"{row['kv_mb_final']:9.2f} {row['prompt_tokens_final']:7d}",
        flush=True,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="*", default=["tiny", "small"], choices=["tiny", "small"])
    parser.add_argument("--prompt-modes", nargs="*", default=["per_step", "dialogue"], choices=["per_step", "dialogue"])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--full-steps", type=int, default=2)
    parser.add_argument("--skip-full", action="store_true")
    parser.add_argument("--retention", default="full")
    parser.add_argument("--retention-kwargs", default="{}", help="JSON dict passed to build_retention")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--dtype", choices=DTYPE_CHOICES, default="auto", help="compute dtype of the full preset")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/policy.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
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
    report["cpu_capability"] = machine["cpu_capability"]
    report["compute"] = machine
    print(f"retention {args.retention} {retention_kwargs}, {args.threads} threads, CPU capability "
          f"{report['cpu_capability']}; latencies are means per step (ms)")
    header = (
        f"{'preset':6s} {'prompt':8s} {'mode':9s} {'steps':>5s} {'GFM':>9s} {'retention':>9s} {'VLM':>9s} {'VLM N=full':>11s} "
        f"{'step':>9s} {'step p50':>9s} {'KV MB':>9s} {'tokens':>7s}"
    )
    print(header)
    reuse_vlm_ms: dict[tuple[str, str], float] = {}
    for preset, mode, steps, dtype in [(p, m, args.steps, "float32") for p in args.presets for m in args.prompt_modes]:
        started = time.perf_counter()
        policy = build(preset, dtype, mode).eval()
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
            f"{preset:6s} {mode:8s} VLM re-encode / reuse: {ratio:.2f}x over all steps, {ratio_full:.2f}x at full "
            f"history; same actions: {same}; max |Δ action logit| {diff:.2e}",
            flush=True,
        )
        reuse_vlm_ms[preset, mode] = reuse_row["vlm_ms"]
        if (preset, "per_step") in reuse_vlm_ms and (preset, "dialogue") in reuse_vlm_ms:
            modes = reuse_vlm_ms[preset, "per_step"] / reuse_vlm_ms[preset, "dialogue"]
            print(f"{preset:6s} VLM per-step / dialogue (both reuse): {modes:.2f}x", flush=True)
            report.setdefault("prompt_mode_ratios", {})[preset] = {"vlm_per_step_over_dialogue": modes}
        report.setdefault("ratios", {})[f"{preset}/{mode}"] = {
            "vlm_reencode_over_reuse": ratio,
            "vlm_reencode_over_reuse_full_history": ratio_full,
            "same_actions": same,
            "max_abs_first_logit_diff": diff,
        }
        args.out.write_text(json.dumps(report, indent=1) + "\n")
        del policy
    if not args.skip_full:
        full_components(args.full_steps, report, args.out, compute_dtype("cpu", args.dtype))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
