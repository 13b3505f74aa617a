"""2D rotary position embedding of VGGT's frame and global attention, and the token positions.

The first half of each head's channels is rotated by the token's row (y), the second half by its
column (x), in "rotate-half" style with base frequency 100. Patches sit at (row + 1, col + 1) and
the special tokens (camera, registers) at (0, 0), where the rotation is the identity. Positions are
the same for every frame: there is no temporal encoding.

Implementation: for given positions the per-token tables `cos [N, hd]` and `signed_sin [N, hd]`
are built once and cached; applying the embedding is then `t·cos + swap(t)·signed_sin`, where
`swap` exchanges the two quarters inside each half (the rotate-half pairing), and the sign of
rotate-half is folded into `signed_sin`. This is the same arithmetic as upstream, in fewer passes.
"""

from __future__ import annotations

import torch
from torch import nn


def token_positions(grid_h: int, grid_w: int, num_special: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """(y, x) positions of one frame's tokens, `[num_special + grid_h * grid_w, 2]` int64."""
    ys = torch.arange(grid_h, device=device).repeat_interleave(grid_w)
    xs = torch.arange(grid_w, device=device).repeat(grid_h)
    patches = torch.stack([ys, xs], dim=-1) + 1
    special = torch.zeros(num_special, 2, dtype=torch.int64, device=device)
    return torch.cat([special, patches], dim=0)


class RotaryEmbedding2D(nn.Module):
    """Applies the 2D RoPE to `tokens: [B, heads, N, head_dim]` given `positions: [N, 2]` int64
    (shared by the batch). Holds no parameters and no state-dict entries."""

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = base
        self._tables: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def tables(self, positions: torch.Tensor, head_dim: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """`(cos, signed_sin)`, each `[N, head_dim]` in `dtype`, for `positions: [N, 2]`."""
        key = (positions.data_ptr(), tuple(positions.shape), positions.device, head_dim, dtype)
        cached = self._tables.get(key)
        if cached is not None and cached[0] is positions:
            return cached[1]
        half = head_dim // 2
        inv_freq = 1.0 / (self.base ** (torch.arange(0, half, 2, device=positions.device).float() / half))
        cos_parts, sin_parts = [], []
        for axis in range(2):
            # as upstream: angles in float32, cast to the compute dtype before cos/sin
            angles = (positions[:, axis].float()[:, None] * inv_freq[None, :]).to(dtype)
            angles = torch.cat([angles, angles], dim=-1)
            cos, sin = angles.cos().to(dtype), angles.sin().to(dtype)
            quarter = half // 2
            cos_parts.append(cos)
            sin_parts.append(torch.cat([-sin[:, :quarter], sin[:, quarter:]], dim=-1))
        result = (torch.cat(cos_parts, dim=-1), torch.cat(sin_parts, dim=-1))
        if len(self._tables) > 64:
            self._tables.clear()
        self._tables[key] = (positions, result)
        return result

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        cos, signed_sin = self.tables(positions, tokens.shape[-1], tokens.dtype)
        swapped = tokens.unflatten(-1, (2, 2, -1)).flip(-2).flatten(-3)
        return tokens * cos + swapped * signed_sin
