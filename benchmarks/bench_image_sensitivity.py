"""How much a randomly initialised `small` policy's answer position depends on its images, per
decoder layer, at Qwen's `initializer_range` 0.02 and at the `small` preset's 1/sqrt(hidden).

One prompt (one instruction, 4 history frames + the current frame) is built for each of `--frames`
different frame sets of one trajectory; every frame set gives the same text. The number per
decoder layer is `answer_state_spread`: the mean distance of the answer position's hidden state from
its mean over the frame sets, divided by its mean norm: 0 means the layer's output at the answer position ignores the
images. A from-scratch policy can only learn from its images through this dependence, so a layer
that shows almost none starts SFT blind (see docs/training.md, "SFT at small scale").

Frames: `--data` (a trajectory root, e.g. runs/traj_v3/train) or synthetic trajectories.

    python benchmarks/bench_image_sensitivity.py
    python benchmarks/bench_image_sensitivity.py --data runs/traj_v3/train

Writes benchmarks/results/image_sensitivity.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

import numpy as np
import torch

from adageovln.compute import format_machine, machine_report
from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import Trajectories
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.policy.diagnostics import answer_state_spread
from adageovln.policy.processor import sample_history
from adageovln.policy.vlm import VLM_PRESETS

PRESET_RANGE = VLM_PRESETS["small"]["text_config"]["initializer_range"]


def sensitivity(policy: AdaGeoVLNPolicy, trajectories: Trajectories, frames: int) -> list[float]:
    """Per decoder layer: `answer_state_spread` over `frames` frame sets of one trajectory."""
    entry = next(e for e in trajectories.entries if e.num_frames >= 5 + frames)
    j = trajectories.entries.index(entry)
    examples = []
    for t in range(5, 5 + frames):
        history = sample_history(t, 4)
        rgb = trajectories.rgb(j, [*history, t])
        pixels = torch.cat([policy.processor.preprocess(np.ascontiguousarray(r))[1] for r in rgb])
        examples.append({"instruction": entry.instructions[0], "num_history": len(history), "actions": [1],
                         "pixel_values": pixels, "geometry": {}})
    return answer_state_spread(policy, examples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", help="trajectory root (default: synthetic trajectories)")
    parser.add_argument("--frames", type=int, default=16, help="frame sets compared")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results/image_sensitivity.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    machine = machine_report()
    print("cpu:", format_machine(machine), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            root = Path(tmp) / "traj"
            write_synthetic(root, num_trajectories=1, frames=5 + args.frames, size=128)
        trajectories = Trajectories(root)
        results = {}
        for value in (0.02, PRESET_RANGE):
            text = VLM_PRESETS["small"]["text_config"]
            saved = text["initializer_range"]
            text["initializer_range"] = value
            try:
                torch.manual_seed(args.seed)
                policy = AdaGeoVLNPolicy.from_preset("small", "none", build_gfm=True,
                                                     corpus=[t for e in trajectories.entries for t in e.instructions]).eval()
            finally:
                text["initializer_range"] = saved
            results[str(value)] = sensitivity(policy, trajectories, args.frames)
    base, ours = results["0.02"], results[str(PRESET_RANGE)]
    print(f"answer-position dependence on the images (answer_state_spread over {args.frames} frame sets), random small policy")
    print(f"{'layer':>5}  {'init 0.02':>10}  {f'init {PRESET_RANGE}':>12}  {'ratio':>8}")
    for k, (a, b) in enumerate(zip(base, ours, strict=True)):
        print(f"{k:>5}  {a:>10.2e}  {b:>12.2e}  {b / a:>7.1f}x")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"data": args.data or "synthetic", "frames": args.frames, "seed": args.seed,
                               "per_layer": results, "machine": platform.processor() or platform.machine(), "compute": machine,
                               "torch": torch.__version__}, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
