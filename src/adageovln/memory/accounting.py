"""Exact GFM-KV memory accounting: what a stream holds at each step, and what it will hold.

Two parts:
- `MemoryMeter` records, at every selection step, the exact K+V bytes of the candidate set
  C_t^g = M_{t-1}^g ∪ (K_t^g, V_t^g) and of the retained memory M_t^g, per layer; it reports the
  episode mean and peak. Every `RetentionPolicy` owns one (`policy.meter`).
- `predict_kv_bytes` computes, from the architecture, frame size and budget alone, the bytes of
  each strategy at step t, so users can size a GPU before running anything.

Bytes count the retained K and V only: 2 (K, V) × heads × head_dim × element size per token and
layer (4096 B for VGGT-1B in bf16); token ids and spare buffer capacity are bookkeeping, not KV.
Special tokens (camera + registers) are KV entries like any other and are counted.
MB = 10^6 bytes, as in the paper's tables.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from adageovln.memory.store import MB, KVMemory


@dataclass
class StepRecord:
    """One selection step: exact K+V bytes per layer, before (candidates) and after (retained)."""

    frame_index: int
    candidate_layer_bytes: list[int]
    retained_layer_bytes: list[int]

    @property
    def candidate_bytes(self) -> int:
        return sum(self.candidate_layer_bytes)

    @property
    def retained_bytes(self) -> int:
        return sum(self.retained_layer_bytes)


@dataclass
class MemoryMeter:
    """Per-step exact byte records of one episode (reset with the policy)."""

    steps: list[StepRecord] = field(default_factory=list)

    def reset(self) -> None:
        self.steps.clear()

    def record(self, frame_index: int, candidate_layer_bytes: list[int], memory: KVMemory) -> None:
        self.steps.append(StepRecord(frame_index, list(candidate_layer_bytes), memory.layer_bytes()))

    def summary(self) -> dict[str, float]:
        """Episode mean / peak of retained and candidate bytes, in MB (10^6 B). Empty episode: zeros."""
        retained = [s.retained_bytes for s in self.steps]
        candidate = [s.candidate_bytes for s in self.steps]
        if not retained:
            return {"steps": 0, "retained_mean_mb": 0.0, "retained_peak_mb": 0.0,
                    "candidate_mean_mb": 0.0, "candidate_peak_mb": 0.0}
        return {
            "steps": len(retained),
            "retained_mean_mb": sum(retained) / len(retained) / MB,
            "retained_peak_mb": max(retained) / MB,
            "candidate_mean_mb": sum(candidate) / len(candidate) / MB,
            "candidate_peak_mb": max(candidate) / MB,
        }


@dataclass(frozen=True)
class KVShape:
    """What fixes the bytes of one token in one layer: `2 * num_heads * head_dim * element_size`."""

    num_layers: int
    num_heads: int
    head_dim: int
    element_size: int  # bytes per element: 2 for bf16/fp16, 4 for fp32

    @property
    def token_bytes(self) -> int:
        """K+V bytes of one token in one layer."""
        return 2 * self.num_heads * self.head_dim * self.element_size


@dataclass(frozen=True)
class PredictedStep:
    """Predicted tokens per layer (per head) at step t, before and after selection.

    `exact` is False where the strategy's per-layer split depends on the data (`infinite`): the
    numbers are then the upper bound min(full, per-layer budget) summed, see `predict_layer_tokens`.
    """

    step: int
    candidate_layer_tokens: tuple[int, ...]
    retained_layer_tokens: tuple[int, ...]
    exact: bool

    def candidate_bytes(self, shape: KVShape) -> int:
        return sum(self.candidate_layer_tokens) * shape.token_bytes

    def retained_bytes(self, shape: KVShape) -> int:
        return sum(self.retained_layer_tokens) * shape.token_bytes


def predict_layer_tokens(
    strategy: str,
    step: int,
    tokens_per_frame: int,
    num_layers: int,
    layer_budgets: tuple[int, ...] | None = None,
    total_budget: int | None = None,
    start_frames: int = 8,
    recent_frames: int = 48,
) -> PredictedStep:
    """Predicted per-layer token counts after the selection of frame `step` (0-based).

    - `full`: (t+1)·P everywhere.
    - `start_recent`: min(t+1, S+R) frames of P tokens.
    - `navigation`, `ghost`: min((t+1)·P, B_g) — both fill their layer budget exactly (TopK over the
      candidates, special tokens included); ghost needs B_g ≥ P for its frame-0 anchor.
    - `infinite`: budgets are re-split every step from the keys, so only the total is predictable once
      pruning starts: the layers then hold at most min(L·(t+1)·P, B_total) tokens in all (returned
      spread evenly, remainder on layer 0, with `exact` False); it needs `total_budget`.
    `strategy` is the base name (leave-one-out variants of `navigation` count as `navigation`).
    """
    if step < 0:
        raise ValueError(f"predict_layer_tokens: step must be >= 0, got {step}")
    p = tokens_per_frame
    full_after = (step + 1) * p
    full_before = step * p  # retained before frame t's tokens were appended, for `full`
    if strategy == "full":
        return PredictedStep(step, (full_after,) * num_layers, (full_after,) * num_layers, True)
    if strategy == "start_recent":
        kept_before = min(step, start_frames + recent_frames) * p
        kept_after = min(step + 1, start_frames + recent_frames) * p
        return PredictedStep(step, (kept_before + p,) * num_layers, (kept_after,) * num_layers, True)
    if strategy == "infinite":
        # Exact while no layer has pruned yet (InfiniteVGGT starts from a uniform split); after that the
        # split follows the keys, and only the total is known: at most min(L·(t+1)·P, B_total).
        if total_budget is None:
            raise ValueError("predict_layer_tokens: 'infinite' needs total_budget")
        exact = full_after <= total_budget // num_layers
        after = _spread(min(num_layers * full_after, total_budget), num_layers)
        before = _spread(min(num_layers * full_before, total_budget), num_layers, plus=p)
        return PredictedStep(step, before, after, exact)
    if layer_budgets is None or len(layer_budgets) != num_layers:
        raise ValueError(f"predict_layer_tokens: {strategy!r} needs {num_layers} layer budgets, got {layer_budgets}")
    if strategy in ("navigation", "ghost"):
        for b in layer_budgets:
            if strategy == "ghost" and b < p:
                raise ValueError(f"predict_layer_tokens: ghost layer budget {b} is below its frame-0 anchor ({p} tokens)")
        before = tuple(min(full_before, b) + p for b in layer_budgets)
        after = tuple(min(full_after, b) for b in layer_budgets)
        return PredictedStep(step, before, after, True)
    raise KeyError(f"predict_layer_tokens: unknown strategy {strategy!r}; choose full, start_recent, navigation, ghost or infinite")


def _spread(total: int, num_layers: int, plus: int = 0) -> tuple[int, ...]:
    base, rest = divmod(total, num_layers)
    return tuple(base + plus + (rest if g == 0 else 0) for g in range(num_layers))
