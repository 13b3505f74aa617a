"""GFM-KV memory and its retention policies."""

from adageovln.memory.retention import EVIDENCE_FIELDS, FrameEvidence, FullRetention, RetentionPolicy
from adageovln.memory.store import MB, KVMemory, LayerKV, TokenLayout

__all__ = [
    "EVIDENCE_FIELDS",
    "MB",
    "FrameEvidence",
    "FullRetention",
    "KVMemory",
    "LayerKV",
    "RetentionPolicy",
    "TokenLayout",
]
