"""GFM-KV memory and its retention policies."""

from adageovln.memory.retention import (
    EVIDENCE_FIELDS,
    RETENTION_POLICIES,
    FrameEvidence,
    FullRetention,
    RetentionPolicy,
    build_retention,
)
from adageovln.memory.store import MB, KVMemory, LayerKV, TokenLayout

__all__ = [
    "EVIDENCE_FIELDS",
    "RETENTION_POLICIES",
    "MB",
    "FrameEvidence",
    "FullRetention",
    "KVMemory",
    "LayerKV",
    "RetentionPolicy",
    "TokenLayout",
    "build_retention",
]
