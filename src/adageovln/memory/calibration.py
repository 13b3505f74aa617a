"""Offline calibration of the layer proportions ρ (GHOST's rule, paper eq. 9).

Frames are streamed one at a time through a stream the caller makes (`GeometryStream` with the full
cache, as GHOST streams StreamVGGT: `adageovln.geometry.calibration`), so memory needs no model. A
forward pre-hook and a forward hook on every global block (VGGT's `aggregator.global_blocks[g]`, the
whole block, residuals included) see the current frame's block input and output `[1, P, C]`; per frame
and layer both cosines are taken (see `memory.budgets` for the two kinds), averaged over all frames
of all sequences, and ρ = softmax(clip(1 − cos, 1e-6, 1) / 0.5).

Default kind: `per_channel`, GHOST's code and the kind behind the shipped `ghost-vggt-1b` profile,
so a calibrated small GFM and the VGGT-1B default follow the same rule; `per_token` is offered.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
import torch.nn.functional as F

from adageovln.memory.budgets import COSINE_KINDS, GHOST_TEMPERATURE, BudgetProfile


def per_token_cosine(x_in: torch.Tensor, x_out: torch.Tensor) -> float:
    """Mean over tokens of cos(x_in[p, :], x_out[p, :]). `x_in, x_out: [..., P, C]`."""
    c = x_in.shape[-1]
    return float(F.cosine_similarity(x_in.reshape(-1, c).float(), x_out.reshape(-1, c).float(), dim=1).mean())


def per_channel_cosine(x_in: torch.Tensor, x_out: torch.Tensor) -> float:
    """Mean over channels of cos(x_in[:, c], x_out[:, c]) across the tokens (GHOST's computation)."""
    c = x_in.shape[-1]
    return float(F.cosine_similarity(x_in.reshape(-1, c).float(), x_out.reshape(-1, c).float(), dim=0).mean())


@dataclass
class LayerCosines:
    """Per-layer cosines averaged over `frames` calibration frames, both kinds."""

    per_token: list[float]
    per_channel: list[float]
    frames: int

    def of(self, kind: str) -> list[float]:
        if kind not in COSINE_KINDS:
            raise ValueError(f"cosine kind must be one of {COSINE_KINDS}, got {kind!r}")
        return self.per_token if kind == "per_token" else self.per_channel


class FrameStream(Protocol):
    """What calibration streams frames through (e.g. `GeometryStream` with full retention)."""

    def reset(self) -> None: ...

    def step(self, frame: torch.Tensor) -> object: ...


@torch.no_grad()
def measure_layer_cosines(blocks: Sequence[torch.nn.Module], new_stream: Callable[[], FrameStream],
                          sequences: Iterable[Iterable[torch.Tensor]], max_frames: int | None = None) -> LayerCosines:
    """Stream each sequence of frames `[3, H, W]` in [0, 1] (a new episode per sequence, at most
    `max_frames` frames each) through `new_stream()` and average the cosines of `blocks` (the
    global attention blocks the stream runs, hooked for the measurement)."""
    sums = {kind: [0.0] * len(blocks) for kind in COSINE_KINDS}
    inputs: dict[int, torch.Tensor] = {}
    handles = []

    def pre_hook(index):
        def hook(module, args):
            inputs[index] = args[0].detach()

        return hook

    def post_hook(index):
        def hook(module, args, output):
            x_in = inputs.pop(index)
            sums["per_token"][index] += per_token_cosine(x_in, output)
            sums["per_channel"][index] += per_channel_cosine(x_in, output)

        return hook

    for g, block in enumerate(blocks):
        handles.append(block.register_forward_pre_hook(pre_hook(g)))
        handles.append(block.register_forward_hook(post_hook(g)))
    frames = 0
    try:
        stream = new_stream()
        for sequence in sequences:
            stream.reset()
            for t, frame in enumerate(sequence):
                if max_frames is not None and t >= max_frames:
                    break
                stream.step(frame)
                frames += 1
    finally:
        for handle in handles:
            handle.remove()
    if frames == 0:
        raise ValueError("measure_layer_cosines: no calibration frames were given")
    return LayerCosines(
        per_token=[s / frames for s in sums["per_token"]],
        per_channel=[s / frames for s in sums["per_channel"]],
        frames=frames,
    )


def calibrate_profile(
    blocks: Sequence[torch.nn.Module],
    new_stream: Callable[[], FrameStream],
    sequences: Iterable[Iterable[torch.Tensor]],
    name: str,
    cosine: str = "per_channel",
    max_frames: int | None = 60,
    temperature: float = GHOST_TEMPERATURE,
    source: str = "",
) -> tuple[BudgetProfile, LayerCosines]:
    """Measure the cosines (`measure_layer_cosines`) and turn them into a `BudgetProfile` of the chosen kind."""
    if cosine not in COSINE_KINDS:
        raise ValueError(f"calibrate_profile: cosine must be one of {COSINE_KINDS}, got {cosine!r}")
    cosines = measure_layer_cosines(blocks, new_stream, sequences, max_frames)
    detail = f"{cosines.frames} frames" + (f"; {source}" if source else "")
    return BudgetProfile.from_cosines(name, cosines.of(cosine), cosine, temperature, detail), cosines
