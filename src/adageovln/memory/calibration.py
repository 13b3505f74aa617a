"""Offline calibration of the layer proportions ρ (GHOST's rule, paper eq. 9).

Frames are streamed one at a time through `GeometryStream` with the full cache (as GHOST streams
StreamVGGT). A forward pre-hook and a forward hook on every `aggregator.global_blocks[g]` (the whole
block, residuals included) see the current frame's block input and output `[1, P, C]`; per frame
and layer both cosines are taken (see `memory.budgets` for the two kinds), averaged over all frames
of all sequences, and ρ = softmax(clip(1 − cos, 1e-6, 1) / 0.5).

Default kind: `per_channel`, GHOST's code and the kind behind the shipped `ghost-vggt-1b` profile,
so a calibrated small GFM and the VGGT-1B default follow the same rule; `per_token` is offered.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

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


@torch.no_grad()
def measure_layer_cosines(model, sequences: Iterable[Iterable[torch.Tensor]], max_frames: int | None = None) -> LayerCosines:
    """Stream each sequence of frames `[3, H, W]` in [0, 1] (a new episode per sequence, at most
    `max_frames` frames each) through `model` (a `VGGT`) and average the global blocks' cosines."""
    from adageovln.geometry import GeometryStream

    blocks = model.aggregator.global_blocks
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
        stream = GeometryStream(model, depths=(), heads=())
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
    model,
    sequences: Iterable[Iterable[torch.Tensor]],
    name: str,
    cosine: str = "per_channel",
    max_frames: int | None = 60,
    temperature: float = GHOST_TEMPERATURE,
    source: str = "",
) -> tuple[BudgetProfile, LayerCosines]:
    """Measure the cosines and turn them into a `BudgetProfile` of the chosen kind."""
    if cosine not in COSINE_KINDS:
        raise ValueError(f"calibrate_profile: cosine must be one of {COSINE_KINDS}, got {cosine!r}")
    cosines = measure_layer_cosines(model, sequences, max_frames)
    detail = f"{cosines.frames} frames" + (f"; {source}" if source else "")
    return BudgetProfile.from_cosines(name, cosines.of(cosine), cosine, temperature, detail), cosines


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


def image_sequences(root, width: int, height: int) -> list[list]:
    """Calibration sequences from a folder: its images (sorted by name) form one sequence, or each
    sub-folder's images form one. Returns lists of lazy loaders; `load_frames` turns them into frames."""
    from pathlib import Path

    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"calibration images: {root} is not a folder")

    def images(folder: Path) -> list[Path]:
        return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    sequences = [images(root)] if images(root) else [images(d) for d in sorted(root.iterdir()) if d.is_dir()]
    sequences = [s for s in sequences if s]
    if not sequences:
        raise FileNotFoundError(f"calibration images: no {IMAGE_SUFFIXES} files in {root} or its sub-folders")
    return [[(p, width, height) for p in s] for s in sequences]


def load_frames(sequence: list) -> Iterable[torch.Tensor]:
    """Frames `[3, H, W]` in [0, 1] of one sequence from `image_sequences`, resized (bicubic), lazily."""
    try:
        from PIL import Image
    except ImportError as exc:  # Pillow is in the `world` extra
        raise ImportError("reading calibration images needs Pillow: pip install -e '.[world]'") from exc
    for path, width, height in sequence:
        with Image.open(path) as image:
            rgb = image.convert("RGB").resize((width, height), Image.Resampling.BICUBIC)
            data = torch.frombuffer(bytearray(rgb.tobytes()), dtype=torch.uint8)
        yield data.reshape(height, width, 3).permute(2, 0, 1).float() / 255.0


def world_sequences(world_dir, width: int, height: int, dataset: str = "r2r", split: str = "train",
                    episodes: int = 13, max_frames: int = 60, camera_preset: str = "vlnce_224") -> Iterable[Iterable[torch.Tensor]]:
    """Calibration sequences from the built-in world (`adageovln world build --out DIR`): the oracle
    follows each of the first `episodes` episodes of (dataset, split); its RGB observations, resized
    to width×height (bilinear, antialiased), form one sequence of at most `max_frames` frames each."""
    from pathlib import Path

    from adageovln.data import load_episodes
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.envs.world.oracle import rollout

    world_dir = Path(world_dir)
    chosen = load_episodes(world_dir, dataset, split)[:episodes]
    if not chosen:
        raise ValueError(f"calibration world: no {dataset}/{split} episodes under {world_dir}")
    env = WorldEnv(WorldEnvConfig(camera_preset=camera_preset, render_depth=False, max_steps=max_frames),
                   scenes_dir=world_dir / "scenes")
    try:
        for episode in chosen:
            _, steps, _ = rollout(env, episode, collect_observations=True)
            yield [_resize(torch.from_numpy(obs.rgb.copy()), width, height) for obs, _ in steps[:max_frames]]
    finally:
        env.close()


def _resize(rgb: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """uint8 `[H0, W0, 3]` → float `[3, height, width]` in [0, 1]."""
    frame = rgb.permute(2, 0, 1).float() / 255.0
    if frame.shape[1:] != (height, width):
        frame = F.interpolate(frame[None], size=(height, width), mode="bilinear", antialias=True, align_corners=False)[0]
    return frame.clamp_(0.0, 1.0)
