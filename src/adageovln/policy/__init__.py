"""The VLM policy: Qwen3.5 with hierarchical geometry fusion, its processor, and the streaming agent."""

from adageovln.constants import ACTION_NAMES
from adageovln.policy.agent import Agent, StepStats
from adageovln.policy.config import PolicyConfig
from adageovln.policy.decoding import Decision
from adageovln.policy.modeling import AdaGeoVLNPolicy
from adageovln.policy.processor import (
    Processor,
    ProcessorConfig,
    Prompt,
    parse_actions,
    sample_history,
)

__all__ = [
    "ACTION_NAMES",
    "AdaGeoVLNPolicy",
    "Agent",
    "Decision",
    "PolicyConfig",
    "Processor",
    "ProcessorConfig",
    "Prompt",
    "StepStats",
    "parse_actions",
    "sample_history",
]
