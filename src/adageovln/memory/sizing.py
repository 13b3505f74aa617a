"""Predicted GFM-KV bytes of each retention strategy, from the architecture alone (GPU sizing).

`predict_steps(policy, layout, num_layers)` turns a configured policy into per-step token counts
(`accounting.predict_layer_tokens`); `memory_table` does it for several strategies at once for a
geometry preset, frame size and episode length (what `adageovln memory` prints).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from adageovln.memory.accounting import KVShape, PredictedStep, predict_layer_tokens
from adageovln.memory.retention import RetentionPolicy, build_retention
from adageovln.memory.store import MB, TokenLayout

DEFAULT_STRATEGIES = (
    "full", "start_recent_8+24", "start_recent_8+48", "ghost", "infinite", "navigation",
)


def predict_steps(policy: RetentionPolicy, layout: TokenLayout, num_layers: int, steps: int) -> list[PredictedStep]:
    """Predicted per-layer tokens at steps 0 … steps−1 for a configured policy."""
    spec = getattr(policy, "budget_spec", None)
    kwargs = {}
    if spec is not None:
        resolved = spec.resolve(layout.tokens_per_frame, num_layers)
        kwargs = {"layer_budgets": resolved.per_layer, "total_budget": resolved.total}
    if policy.name == "start_recent":
        kwargs = {"start_frames": policy.start_frames, "recent_frames": policy.recent_frames}
    return [predict_layer_tokens(policy.name, t, layout.tokens_per_frame, num_layers, **kwargs) for t in range(steps)]


@dataclass(frozen=True)
class StrategyMemory:
    """Predicted K+V of one strategy over an episode, in MB (10^6 B)."""

    strategy: str
    total_budget: int | None  # aggregate layer tokens, None for frame-based or unbounded strategies
    final_mb: float  # retained after the last step
    mean_mb: float  # retained, mean over steps
    peak_mb: float  # retained, max over steps
    peak_candidate_mb: float  # candidate set (retained + current frame), max over steps: the working peak
    exact: bool  # False where only an upper bound is known (infinite once it prunes)


def memory_table(
    strategies: Sequence[str],
    layout: TokenLayout,
    shape: KVShape,
    steps: int,
    budget: str | int | None = None,
    budget_profile: str | None = None,
) -> list[StrategyMemory]:
    """Predicted memory of each named strategy. `budget` / `budget_profile` override the policies'
    defaults for every budgeted strategy (navigation 900K, ghost and infinite 1.2M)."""
    if steps < 1:
        raise ValueError(f"memory_table: the episode needs at least 1 step, got {steps}")
    rows = []
    for name in strategies:
        kwargs = {"relevance_encoder": _never_called}
        if budget is not None:
            kwargs["budgets"] = budget
        if budget_profile is not None:
            kwargs["budget_profile"] = budget_profile
        policy = build_retention(name, **kwargs)
        predicted = predict_steps(policy, layout, shape.num_layers, steps)
        retained = [p.retained_bytes(shape) for p in predicted]
        spec = getattr(policy, "budget_spec", None)
        rows.append(StrategyMemory(
            strategy=name,
            total_budget=None if spec is None else spec.resolve(layout.tokens_per_frame, shape.num_layers).total,
            final_mb=retained[-1] / MB,
            mean_mb=sum(retained) / len(retained) / MB,
            peak_mb=max(retained) / MB,
            peak_candidate_mb=max(p.candidate_bytes(shape) for p in predicted) / MB,
            exact=all(p.exact for p in predicted),
        ))
    return rows


def _never_called(tokens: torch.Tensor) -> torch.Tensor:
    raise RuntimeError("memory sizing builds policies for their budgets only; it never runs them")
