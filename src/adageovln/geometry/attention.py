"""Global attention over a long KV memory, streamed in key blocks (online softmax).

`blocked_attention(q, k, v, mask)` equals `F.scaled_dot_product_attention(q, k, v, attn_mask=mask)`
up to floating-point reordering. It walks the keys in blocks of `block` entries: per block the
scores `S = q·Kᵀ / √d` come from one fp32 matmul (bf16 inputs are widened: rounding the scores
to bf16 would cost ~0.1 absolute at |S| ~ 30), the running row maximum, the rescaling and the
exponentials are fp32, and `exp(S − m)·V` is a second matmul in the inputs' dtype (the
probabilities rounded to it, as SDPA's CPU kernel does); only `[B, H, Nq, block]` scores are held.

Where it is used: nowhere by default, by measurement. `benchmarks/bench_attention.py` times it
next to PyTorch's SDPA (whose CPU kernel is a fused flash-attention loop of the same algorithm) on
the streaming step's shapes in one run; on the CPU measured (docs/performance.md) SDPA was 2–5×
faster in fp32 and bf16 at every memory length, so the geometry model keeps SDPA. The kernel stays
as the exact, readable statement of what the fused kernels compute, and as the benchmark's
reference for a faster implementation on another machine.
"""

from __future__ import annotations

import math

import torch


def blocked_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    mask: torch.Tensor | None = None,
    block: int = 4096,
) -> torch.Tensor:
    """Softmax attention with the keys streamed in blocks.

    `q: [B, H, Nq, d]`, `k, v: [B, H, Nk, d]` (one floating dtype), `mask: bool [Nq, Nk]` (or
    broadcastable to `[B, H, Nq, Nk]`; True = attend) or None. Returns `[B, H, Nq, d]` in q's
    dtype. A query row whose mask is all False returns zeros (SDPA returns NaN there).
    """
    if q.dim() != 4 or k.shape != v.shape or k.shape[:2] != q.shape[:2] or k.shape[-1] != q.shape[-1]:
        raise ValueError(
            f"blocked_attention: q {tuple(q.shape)} must be [B, H, Nq, d] and k, v {tuple(k.shape)} / "
            f"{tuple(v.shape)} [B, H, Nk, d] with the same B, H, d"
        )
    if block <= 0:
        raise ValueError(f"blocked_attention: block must be positive, got {block}")
    if mask is not None and mask.dtype != torch.bool:
        raise ValueError(f"blocked_attention: mask must be bool (True = attend), got {mask.dtype}")
    b, h, nq, d = q.shape
    nk = k.shape[2]
    q32 = q.float() * (1.0 / math.sqrt(d))
    row_max = torch.full((b, h, nq, 1), float("-inf"), dtype=torch.float32, device=q.device)
    row_sum = torch.zeros((b, h, nq, 1), dtype=torch.float32, device=q.device)
    out = torch.zeros((b, h, nq, d), dtype=torch.float32, device=q.device)
    for start in range(0, nk, block):
        end = min(start + block, nk)
        scores = torch.matmul(q32, k[:, :, start:end].float().transpose(-1, -2))  # [B, H, Nq, blk] fp32
        if mask is not None:
            scores.masked_fill_(~mask[..., start:end], float("-inf"))
        new_max = torch.maximum(row_max, scores.amax(dim=-1, keepdim=True))
        safe_max = new_max.masked_fill(new_max == float("-inf"), 0.0)  # rows with nothing visible yet
        scores.sub_(safe_max).exp_()
        rescale = (row_max - safe_max).exp_()
        row_sum.mul_(rescale).add_(scores.sum(dim=-1, keepdim=True))
        out.mul_(rescale).add_(torch.matmul(scores.to(v.dtype), v[:, :, start:end]).float())
        row_max = new_max
    return out.div_(row_sum.clamp_min(torch.finfo(torch.float32).tiny)).to(q.dtype)
