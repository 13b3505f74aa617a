"""GFM-KV memory and its retention policies.

Importing the package registers every policy name in `RETENTION_POLICIES`:
`full`, `start_recent` (+ `start_recent_8+24`, `start_recent_8+48`), `infinite`, `ghost`,
`navigation` (+ `navigation_wo_instruction`, `navigation_wo_confidence`, `navigation_wo_transition`).
"""

from adageovln.memory.accounting import KVShape, MemoryMeter, predict_layer_tokens
from adageovln.memory.budgets import (
    BUDGET_PRESETS,
    BudgetProfile,
    BudgetSpec,
    LayerBudgets,
    load_profile,
    resolve_budgets,
    total_budget,
)
from adageovln.memory.ghost import GhostRetention
from adageovln.memory.infinite import InfiniteRetention
from adageovln.memory.navigation_retention import NavigationRetention, SignalWeights
from adageovln.memory.retention import (
    EVIDENCE_FIELDS,
    RETENTION_POLICIES,
    FrameEvidence,
    FullRetention,
    RetentionPolicy,
    build_retention,
)
from adageovln.memory.segmentation import split_instruction
from adageovln.memory.start_recent import StartRecentRetention
from adageovln.memory.store import MB, KVMemory, LayerKV, TokenLayout

__all__ = [
    "BUDGET_PRESETS",
    "EVIDENCE_FIELDS",
    "MB",
    "RETENTION_POLICIES",
    "BudgetProfile",
    "BudgetSpec",
    "FrameEvidence",
    "FullRetention",
    "GhostRetention",
    "InfiniteRetention",
    "KVMemory",
    "KVShape",
    "LayerBudgets",
    "LayerKV",
    "MemoryMeter",
    "NavigationRetention",
    "RetentionPolicy",
    "SignalWeights",
    "StartRecentRetention",
    "TokenLayout",
    "build_retention",
    "load_profile",
    "predict_layer_tokens",
    "resolve_budgets",
    "split_instruction",
    "total_budget",
]
