"""Hierarchical GFM→VLM fusion (paper §III-B, eqs. 2–6)."""

from adageovln.fusion.branch import FusionBranch, group_2x2
from adageovln.fusion.config import MAPPINGS, FusionConfig, resolve_mapping
from adageovln.fusion.hierarchical import HierarchicalFusion, InjectionPlan, site_key

__all__ = [
    "MAPPINGS",
    "FusionBranch",
    "FusionConfig",
    "HierarchicalFusion",
    "InjectionPlan",
    "group_2x2",
    "resolve_mapping",
    "site_key",
]
