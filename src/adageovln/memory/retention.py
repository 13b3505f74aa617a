"""The retention interface: what a policy sees after each geometry step, and the `full` policy.

After frame t's VGGT pass, the memory of every global layer g holds the candidate set
C_t^g = M_{t-1}^g ∪ (K_t^g, V_t^g). `GeometryStream` then calls `policy.select(memory, evidence)`,
which evicts in place to give M_t^g. Selection therefore changes the context of frame t+1, never
that of frame t.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from adageovln.memory.accounting import MemoryMeter
from adageovln.memory.store import KVMemory

# Names of the per-frame outputs a policy may ask the stream to compute (`RetentionPolicy.needs`).
EVIDENCE_FIELDS = frozenset({"depth", "depth_conf", "point_conf", "pose_enc", "patch_embed_tokens"})


@dataclass
class FrameEvidence:
    """What the geometry model said about the frame just inserted (batch size 1).

    - `frame_index`: index of the frame in the episode (0-based).
    - `features`: aggregator depth -> patch tokens `[grid_h * grid_w, 2C]` (frame ‖ global output).
    - `depth`: `[H, W]` metric-free depth (exp activation), `depth_conf` / `point_conf`: `[H, W]` in (1, ∞).
    - `pose_enc`: `[9]` absT_quaR_FoV camera encoding.
    - `patch_embed_tokens`: `[grid_h * grid_w, C]` patch-embedding output (DINO tokens).
    Fields the policy did not ask for (see `RetentionPolicy.needs`) may be None.
    """

    frame_index: int
    features: dict[int, torch.Tensor] = field(default_factory=dict)
    depth: torch.Tensor | None = None
    depth_conf: torch.Tensor | None = None
    point_conf: torch.Tensor | None = None
    pose_enc: torch.Tensor | None = None
    patch_embed_tokens: torch.Tensor | None = None


class _Unchanged:
    """Default of `RetentionPolicy.reset`: keep the instruction of the previous reset."""

    def __repr__(self) -> str:
        return "UNCHANGED"


UNCHANGED = _Unchanged()


class RetentionPolicy:
    """Decides which candidate K/V entries each global layer keeps.

    Subclasses set `name`, declare the evidence they read in `needs` (a subset of
    `EVIDENCE_FIELDS`) and the aggregator depths they read in `needs_depths`, and implement `evict`.
    `select` (what the stream calls) records the exact candidate and retained bytes of every step in
    `self.meter` around `evict`. (A subclass may override `select` itself; it then does its own
    accounting.)
    """

    name: str = ""
    needs: frozenset[str] = frozenset()
    needs_depths: frozenset[int] = frozenset()

    def __init__(self) -> None:
        self.meter = MemoryMeter()
        self.segment_embeddings: torch.Tensor | None = None

    def reset(self, segment_embeddings: torch.Tensor | None | _Unchanged = UNCHANGED) -> None:
        """Forget per-episode state (and the meter); called when a new episode starts.

        `segment_embeddings: [J, D]`, one L2-normalised embedding per instruction segment (used by
        instruction-aware policies), or None when there is no instruction. Called without it — as
        `GeometryStream.reset()` does — the instruction of the previous call is kept, so the agent's
        `policy.reset(segments)` holds whether it runs before or after the stream's reset.
        """
        self.meter = MemoryMeter()
        if not isinstance(segment_embeddings, _Unchanged):
            if segment_embeddings is not None and segment_embeddings.dim() != 2:
                raise ValueError(f"{type(self).__name__}.reset: segment_embeddings must be [J, D], got {tuple(segment_embeddings.shape)}")
            self.segment_embeddings = segment_embeddings
        elif not hasattr(self, "segment_embeddings"):
            self.segment_embeddings = None

    def select(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        """Evict in place from every layer of `memory` (see `LayerKV.retain`), recording the bytes."""
        candidate_bytes = memory.layer_bytes()
        self.evict(memory, evidence)
        self.meter.record(evidence.frame_index, candidate_bytes, memory)

    def evict(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        """Turn the candidate set of every layer into its retained memory, in place."""
        raise NotImplementedError(f"{type(self).__name__} must implement evict() (or override select())")


class FullRetention(RetentionPolicy):
    """Keep everything (StreamVGGT): memory grows by one frame of tokens per step."""

    name = "full"

    def evict(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        return None


def build_retention(name: str, **kwargs) -> RetentionPolicy:
    """Build a retention policy by its config name (see `RETENTION_POLICIES`).

    The shared context kwargs (`budgets`, `budget_profile`, `relevance_encoder`) are passed only to the
    policies that take them, so one call site can build any policy; any other kwarg the policy does not
    take is an error.
    """
    if name not in RETENTION_POLICIES:
        raise KeyError(f"unknown retention policy {name!r}; choose one of {sorted(RETENTION_POLICIES)}")
    factory = RETENTION_POLICIES[name]
    accepted = set(inspect.signature(factory).parameters)
    passed = {k: v for k, v in kwargs.items() if k in accepted or k not in SHARED_KWARGS}
    unknown = set(passed) - accepted
    if unknown:
        raise TypeError(f"retention policy {name!r} takes no argument(s) {sorted(unknown)}; it takes {sorted(accepted)}")
    return factory(**passed)


# Context every call site may pass; policies that do not use it ignore it.
SHARED_KWARGS = frozenset({"budgets", "budget_profile", "relevance_encoder"})

# name -> factory (a class or a function returning a policy). Filled by the policy modules, which
# `adageovln.memory` imports, so every name is registered once the package is imported.
RETENTION_POLICIES: dict[str, Callable[..., RetentionPolicy]] = {"full": FullRetention}


def register_retention(name: str, factory: Callable[..., RetentionPolicy]) -> None:
    if name in RETENTION_POLICIES:
        raise ValueError(f"retention policy {name!r} is registered twice")
    RETENTION_POLICIES[name] = factory
