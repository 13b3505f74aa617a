"""`infinite`: InfiniteVGGT's rolling memory (notes: vggt_family.md §3.1).

- Anchor: every token of frame 0 (camera and registers included) is never evicted; it counts
  toward the layer budget.
- Per layer g, when it holds more than B_g(t) entries: the keys of the non-anchor entries are
  L2-normalised (per head; their norms are kept by the memory, computed once per entry,
  `LayerKV.key_norms`), scored by their dot product with the head's mean normalised key, and
  the B_g(t) − anchor entries with the **lowest** score (the most distinctive keys) are kept,
  independently per head. The layer's mean score is remembered in `last_scores[g]`.
- Budgets: B_g(t) = int(softmax((1 − last_scores) / 0.5)_g · B_total), recomputed before every
  selection from the last score of each layer (0 before a layer first prunes, so the split starts
  uniform and only `budgets`' total matters). Default total: the `1.2M` preset (Table IV).
Differences from upstream: selection runs after frame t's pass (the framework's contract), whereas
InfiniteVGGT prunes before the current frame attends; kept entries are not re-sorted to time order
(attention is order-invariant; see `LayerKV.retain`).
"""

from __future__ import annotations

from pathlib import Path

import torch

from adageovln.memory.budgets import BudgetSpec
from adageovln.memory.retention import UNCHANGED, FrameEvidence, RetentionPolicy, register_retention
from adageovln.memory.store import KVMemory

INFINITE_TEMPERATURE = 0.5


class InfiniteRetention(RetentionPolicy):
    name = "infinite"

    def __init__(self, budgets="1.2M", budget_profile: str | Path = "uniform") -> None:
        super().__init__()
        self.budget_spec = BudgetSpec(budgets, budget_profile)
        self.last_scores: torch.Tensor | None = None  # [L] float32

    def reset(self, segment_embeddings=UNCHANGED) -> None:
        super().reset(segment_embeddings)
        self.last_scores = None

    def layer_budgets(self, num_layers: int, total: int) -> list[int]:
        """B_g(t) from the current `last_scores` (uniform before any pruning)."""
        scores = self.last_scores if self.last_scores is not None else torch.zeros(num_layers)
        proportions = torch.softmax((1.0 - scores.double()) / INFINITE_TEMPERATURE, dim=0)
        return [int(p * total) for p in proportions.tolist()]

    @staticmethod
    def key_scores(keys: torch.Tensor, anchor: torch.Tensor, norms: torch.Tensor | None = None) -> torch.Tensor:
        """⟨k̂_n, mean of the non-anchor k̂⟩ per head, `[H, N]` float32, with k̂ = k / max(‖k‖, 1e-12).

        `keys: [H, N, hd]`, `anchor: [H, N]` bool, `norms: [H, N]` float32 ‖k‖ if already known
        (`LayerKV.key_norms`, kept incrementally), else computed here. Computed as (k · m) / ‖k‖
        with m = Σ k/‖k‖ / count, so the normalised keys are never materialised.
        """
        k = keys.float()
        norms = k.norm(dim=-1) if norms is None else norms
        inv_norm = norms.clamp_min(1e-12).reciprocal()  # [H, N]
        weight = inv_norm.masked_fill(anchor, 0.0)
        count = (~anchor).sum(dim=1, keepdim=True).clamp(min=1)
        mean_key = torch.einsum("hn,hnd->hd", weight, k) / count
        return torch.einsum("hnd,hd->hn", k, mean_key) * inv_norm

    def evict(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        num_layers = len(memory)
        total = self.budget_spec.resolve(memory.layout.tokens_per_frame, num_layers).total
        if self.last_scores is None:
            self.last_scores = torch.zeros(num_layers)
        budgets = self.layer_budgets(num_layers, total)
        anchor_tokens = memory.layout.tokens_per_frame
        for g, (layer, budget) in enumerate(zip(memory.layers, budgets)):
            if layer.length <= budget:
                continue
            if budget < anchor_tokens:
                raise ValueError(
                    f"infinite: layer {g} budget {budget} is below the frame-0 anchor ({anchor_tokens} tokens); "
                    f"raise the total budget (now {total})"
                )
            anchor = memory.layout.frame_of(layer.ids) == 0  # [H, N]
            scores = self.key_scores(layer.keys, anchor, layer.key_norms())
            self.last_scores[g] = float(scores[~anchor].mean())
            # Keeping the budget − anchor lowest scores = evicting the N − budget highest ones; the
            # latter is a small top-k (about one frame per step).
            ranked = scores.masked_fill(anchor, float("-inf"))
            evicted = torch.topk(ranked, layer.length - budget, dim=1, largest=True).indices
            mask = torch.ones_like(anchor)
            mask.scatter_(1, evicted, False)
            layer.retain(mask)


register_retention("infinite", InfiniteRetention)
