"""`navigation` (ours): navigation-aware GFM-KV retention (paper §III-C, eqs. 3–10).

At the selection of frame t, per global layer g whose candidate set exceeds its budget B_g:
  S_{t,g}(f, p) = λ_r z(r_{f,p}) + λ_c z(c_{f,p}) + λ_ν z(ν_{f|t}),   M_t^g = TopK(C_t^g, S, B_g)
with z the z-score over the layer's candidate patches (special tokens excluded) at step t.
- r (instruction relevance) and c (geometric confidence) are computed once per frame, when the frame
  is inserted, on the 2×2 group grid, mapped to each group's source patches, cached, and shared by all
  layers (`memory.signals`). ν (transition novelty) is refreshed every step over all observed frames.
- u, the grouped tokens projected into the VLM space before gating and scaling, comes from the
  `relevance_encoder` callable: patch tokens `[grid_h·grid_w, 2C]` of aggregator depth
  `relevance_depth` (11) → `[(grid_h//2)·(grid_w//2), D]`. ν's descriptor uses the same u.
- Segment embeddings e_j `[J, D]` arrive through `reset`; none (or J = 0) makes r constant, so its
  z-score is 0 and the instruction does not rank anything.
Special tokens (camera + registers) are not scored themselves: each takes the best score among its
frame's candidate patches in that layer and wins ties against patches, so a frame's special tokens
stay while any of its patches ranks among the kept, and are the first to go once none does (score
−inf when the frame has no candidate patch left). They count toward B_g like every entry, so a
layer holds exactly min(|C_t^g|, B_g) entries. Ties are broken toward newer tokens.
Selection is head-shared (every head of a layer keeps the same tokens). No frame is anchored.
Variants: `navigation_wo_instruction`, `navigation_wo_confidence`, `navigation_wo_transition` set
one weight to 0; `weights=(λ_r, λ_c, λ_ν)` configures all three. Default budget: `900K`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import torch

from adageovln.memory.budgets import BudgetSpec
from adageovln.memory.retention import UNCHANGED, FrameEvidence, RetentionPolicy, register_retention
from adageovln.memory.signals import (
    NoveltyTracker,
    confidence,
    descriptor,
    group_grid,
    patch_to_group,
    relevance,
    top_entries,
    zscore,
)
from adageovln.memory.store import KVMemory, TokenLayout


@dataclass(frozen=True)
class SignalWeights:
    """λ_r, λ_c, λ_ν of the joint score (equal by default, as in the paper)."""

    relevance: float = 1.0
    confidence: float = 1.0
    novelty: float = 1.0

    def __post_init__(self) -> None:
        values = (self.relevance, self.confidence, self.novelty)
        if any(v < 0 for v in values) or not any(values):
            raise ValueError(f"navigation: weights must be >= 0 and not all 0, got {values}")


class NavigationRetention(RetentionPolicy):
    name = "navigation"

    def __init__(
        self,
        budgets="900K",
        relevance_encoder: Callable[[torch.Tensor], torch.Tensor] | None = None,
        weights: SignalWeights | tuple[float, float, float] = SignalWeights(),
        relevance_depth: int = 11,
        budget_profile: str | Path = "ghost-vggt-1b",
    ) -> None:
        super().__init__()
        self.weights = weights if isinstance(weights, SignalWeights) else SignalWeights(*weights)
        self.uses_u = bool(self.weights.relevance or self.weights.novelty)
        if self.uses_u and relevance_encoder is None:
            raise ValueError(
                "navigation: relevance and novelty need relevance_encoder (Φ_11 before gating: patch tokens "
                "[grid_h*grid_w, 2C] -> [(grid_h//2)*(grid_w//2), D]); pass build_retention(..., relevance_encoder=...)"
            )
        self.relevance_encoder = relevance_encoder
        self.relevance_depth = relevance_depth
        self.needs = frozenset({"depth_conf", "point_conf"}) if self.weights.confidence else frozenset()
        self.needs_depths = frozenset({relevance_depth}) if self.uses_u else frozenset()
        self.budget_spec = BudgetSpec(budgets, budget_profile)
        self.reset()

    def reset(self, segment_embeddings=UNCHANGED) -> None:
        super().reset(segment_embeddings)
        self.relevance_table: torch.Tensor | None = None  # [frames, num_patches] r per source patch
        self.confidence_table: torch.Tensor | None = None  # [frames, num_patches] c per source patch
        self.novelty = NoveltyTracker()
        self.frames_inserted = 0

    # -- per-frame signals, at insertion ------------------------------------------------------
    def _insert(self, layout: TokenLayout, evidence: FrameEvidence, device: torch.device) -> None:
        group_of = patch_to_group(layout.grid_h, layout.grid_w, device)
        num_groups = group_grid(layout.grid_h, layout.grid_w)
        num_groups = num_groups[0] * num_groups[1]
        r = torch.full((layout.num_patches,), 0.5, device=device)
        c = torch.zeros(layout.num_patches, device=device)
        if self.uses_u:
            tokens = evidence.features.get(self.relevance_depth)
            if tokens is None:
                raise ValueError(
                    f"navigation: FrameEvidence.features has no depth {self.relevance_depth} "
                    f"(has {sorted(evidence.features)}); the stream must provide policy.needs_depths"
                )
            with torch.no_grad():
                u = self.relevance_encoder(tokens)
            if u.dim() != 2 or u.shape[0] != num_groups:
                raise ValueError(
                    f"navigation: relevance_encoder returned {tuple(u.shape)}, expected [{num_groups}, D] "
                    f"for a {layout.grid_h}x{layout.grid_w} patch grid"
                )
            u = u.to(device=device, dtype=torch.float32)
            if self.weights.relevance:
                r = relevance(u, self.segment_embeddings)[group_of]
            if self.weights.novelty:
                self.novelty.add(descriptor(u))
        if self.weights.confidence:
            if evidence.depth_conf is None or evidence.point_conf is None:
                raise ValueError("navigation: FrameEvidence.depth_conf / point_conf are None; the stream must fill policy.needs")
            c = confidence(evidence.depth_conf.to(device), evidence.point_conf.to(device), layout.grid_h, layout.grid_w)[group_of]
        self.relevance_table = _append_row(self.relevance_table, r)
        self.confidence_table = _append_row(self.confidence_table, c)
        self.frames_inserted += 1

    def novelty_per_frame(self, device: torch.device) -> torch.Tensor:
        """ν_{f|t} of every observed frame, `[frames]` (zeros when transition is off)."""
        if not self.weights.novelty:
            return torch.zeros(self.frames_inserted, device=device)
        return self.novelty.novelty().to(device)

    # -- per-layer scores and TopK ------------------------------------------------------------
    def scores(self, layout: TokenLayout, ids: torch.Tensor, novelty: torch.Tensor) -> torch.Tensor:
        """Joint score of each candidate entry `ids: [N]` (special tokens: their frame's best patch). `[N]` float32."""
        frame = layout.frame_of(ids)
        patch = layout.patch_index(ids)
        is_patch = patch >= 0
        pf, pp = frame[is_patch], patch[is_patch]
        w = self.weights
        s = torch.zeros(pf.shape[0], device=ids.device)
        if w.relevance:
            s += w.relevance * zscore(self.relevance_table[pf, pp])
        if w.confidence:
            s += w.confidence * zscore(self.confidence_table[pf, pp])
        if w.novelty:
            s += w.novelty * zscore(novelty[pf])
        best = torch.full((self.frames_inserted,), float("-inf"), device=ids.device)
        best.scatter_reduce_(0, pf, s, reduce="amax", include_self=True)
        score = best[frame]
        score[is_patch] = s
        return score

    def evict(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        layout = memory.layout
        if evidence.frame_index != self.frames_inserted:
            raise ValueError(
                f"navigation: got frame {evidence.frame_index} after {self.frames_inserted} frames; call policy.reset() at episode start"
            )
        device = memory.layers[0].device
        self._insert(layout, evidence, device)
        budgets = self.budget_spec.resolve(layout.tokens_per_frame, len(memory))
        novelty = self.novelty_per_frame(device)
        for layer, budget in zip(memory.layers, budgets):
            if layer.length <= budget:
                continue
            ids = layer.ids[0]
            score = self.scores(layout, ids, novelty)
            layer.retain(top_entries(score, ids, budget, prefer=layout.is_special(ids)))


def _append_row(table: torch.Tensor | None, row: torch.Tensor) -> torch.Tensor:
    """Append `row: [P]` to a `[F, P]` table (frames are few: F ≤ episode length)."""
    return row[None].clone() if table is None else torch.cat([table, row[None]])


register_retention("navigation", NavigationRetention)
register_retention("navigation_wo_instruction", partial(NavigationRetention, weights=SignalWeights(0.0, 1.0, 1.0)))
register_retention("navigation_wo_confidence", partial(NavigationRetention, weights=SignalWeights(1.0, 0.0, 1.0)))
register_retention("navigation_wo_transition", partial(NavigationRetention, weights=SignalWeights(1.0, 1.0, 0.0)))
