"""VGGT's aggregator: patch embedding, camera/register tokens, and `depth` alternating frame and
global attention blocks.

Layer i's output is `cat(frame_block_i output, global_block_i output)` along channels,
`[B, S, P, 2C]`, with P = 1 + R + grid_h·grid_w tokens per frame (camera, R registers, patches).
Frame 0 of an episode uses slot 0 of `camera_token` / `register_token`, every later frame slot 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch
from torch import nn

from adageovln.geometry.config import VGGTConfig
from adageovln.geometry.dino import ConvPatchEmbed, DinoPatchEmbed
from adageovln.geometry.layers import Block, KVExtender
from adageovln.geometry.rope import RotaryEmbedding2D, token_positions

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def frame_causal_mask(num_frames: int, tokens_per_frame: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Boolean `[S·P, S·P]` mask, True where a query's frame is at or after the key's frame."""
    frame = torch.arange(num_frames, device=device).repeat_interleave(tokens_per_frame)
    return frame[:, None] >= frame[None, :]


class Aggregator(nn.Module):
    def __init__(self, config: VGGTConfig) -> None:
        super().__init__()
        c = config.embed_dim
        self.config = config
        if config.patch_embed == "dinov2":
            self.patch_embed: nn.Module = DinoPatchEmbed(config.dino, config.patch_size)
        else:
            self.patch_embed = ConvPatchEmbed(config.patch_size, c)
        self.rope = RotaryEmbedding2D(config.rope_freq)

        def block() -> Block:
            return Block(c, config.num_heads, config.mlp_ratio, config.init_values, qk_norm=True, rope=self.rope)

        self.frame_blocks = nn.ModuleList(block() for _ in range(config.depth))
        self.global_blocks = nn.ModuleList(block() for _ in range(config.depth))
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, c) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, config.num_register_tokens, c) * 1e-6)
        self.patch_start_idx = config.num_special_tokens
        self.reset_buffers()
        self._positions: dict[tuple, torch.Tensor] = {}

    def reset_buffers(self, device: torch.device | str | None = None) -> None:
        """(Re)create the non-persistent ImageNet normalisation buffers (float32), e.g. after a meta-device load."""
        self.register_buffer("_mean", torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1), persistent=False)

    def grid(self, height: int, width: int) -> tuple[int, int]:
        p = self.config.patch_size
        if height % p or width % p:
            raise ValueError(
                f"image size {height}×{width} is not a multiple of the patch size {p}; "
                f"resize or crop to e.g. {height // p * p}×{width // p * p}"
            )
        return height // p, width // p

    def positions(self, grid_h: int, grid_w: int, frames: int, device: torch.device) -> torch.Tensor:
        """RoPE positions of `frames` frames' tokens, `[frames·P, 2]`, cached so RoPE tables are reused."""
        key = (grid_h, grid_w, frames, device)
        if key not in self._positions:
            one = token_positions(grid_h, grid_w, self.patch_start_idx, device)
            self._positions[key] = one.repeat(frames, 1)
        return self._positions[key]

    def embed_patches(self, images: torch.Tensor) -> torch.Tensor:
        """`images: [N, 3, H, W]` in [0, 1] → patch-embedding tokens `[N, grid_h·grid_w, C]`."""
        images = (images.float() - self._mean.float()) / self._std.float()
        return self.patch_embed(images.to(self.camera_token.dtype))

    def special_tokens(self, frame_indices: Sequence[int]) -> torch.Tensor:
        """Camera + register tokens of the given episode frame indices, `[S, 1 + R, C]`."""
        slots = torch.tensor([0 if f == 0 else 1 for f in frame_indices], device=self.camera_token.device)
        return torch.cat([self.camera_token[0, slots], self.register_token[0, slots]], dim=1)

    def _tokens(self, images: torch.Tensor, first_frame_index: int) -> tuple[torch.Tensor, torch.Tensor]:
        b, s = images.shape[:2]
        patches = self.embed_patches(images.flatten(0, 1))
        special = self.special_tokens(range(first_frame_index, first_frame_index + s))
        tokens = torch.cat([special.repeat(b, 1, 1), patches], dim=1)
        return tokens, patches

    def forward(
        self,
        images: torch.Tensor,
        causal: bool = False,
        keep_layers: Iterable[int] | None = None,
    ) -> tuple[dict[int, torch.Tensor], torch.Tensor]:
        """Batch forward over whole sequences.

        `images: [B, S, 3, H, W]` in [0, 1]. Global attention is bidirectional (VGGT) or, with
        `causal=True`, frame-causal (StreamVGGT's batch mode). Returns `({i: [B, S, P, 2C]}` for the
        layers in `keep_layers` (all by default)`, patch_tokens [B·S, grid_h·grid_w, C])`.
        """
        b, s, _, h, w = images.shape
        grid_h, grid_w = self.grid(h, w)
        keep = set(range(self.config.depth)) if keep_layers is None else set(keep_layers)
        x, patches = self._tokens(images, 0)
        p, c = x.shape[1], x.shape[2]
        pos = self.positions(grid_h, grid_w, 1, x.device)
        pos_global = self.positions(grid_h, grid_w, s, x.device)
        mask = frame_causal_mask(s, p, x.device) if causal else None
        outputs: dict[int, torch.Tensor] = {}
        for i in range(self.config.depth):
            x = self.frame_blocks[i](x, pos=pos)
            frame_out = x
            x = self.global_blocks[i](x.reshape(b, s * p, c), pos=pos_global, mask=mask).reshape(b * s, p, c)
            if i in keep:
                outputs[i] = torch.cat([frame_out, x], dim=-1).reshape(b, s, p, 2 * c)
        return outputs, patches

    def stream_step(
        self,
        image: torch.Tensor,
        frame_index: int,
        caches: Sequence[KVExtender],
        keep_layers: Iterable[int],
    ) -> tuple[dict[int, torch.Tensor], torch.Tensor]:
        """One frame of a stream: global attention over `caches[i]` (retained K/V) plus the frame.

        `image: [1, 3, H, W]` in [0, 1]; `frame_index` is the frame's index in the episode (it picks
        the camera/register slot). Returns `({i: [1, 1, P, 2C]}, patch_tokens [1, grid_h·grid_w, C])`.
        """
        _, _, h, w = image.shape
        grid_h, grid_w = self.grid(h, w)
        keep = set(keep_layers)
        x, patches = self._tokens(image.unsqueeze(1), frame_index)
        pos = self.positions(grid_h, grid_w, 1, x.device)
        outputs: dict[int, torch.Tensor] = {}
        for i in range(self.config.depth):
            x = self.frame_blocks[i](x, pos=pos)
            frame_out = x
            x = self.global_blocks[i](x, pos=pos, cache=caches[i])
            if i in keep:
                outputs[i] = torch.cat([frame_out, x], dim=-1).unsqueeze(1)
        return outputs, patches
