"""Agent-loop validation during SFT: the current policy's rollouts in the built-in world."""

from __future__ import annotations

from collections.abc import Callable

from adageovln.evaluation.rollouts import policy_actor
from adageovln.evaluation.world_eval import evaluate_in_world


def world_validator(root, split: str = "val_unseen", num: int = 4, retention: str = "full", max_steps: int = 150) -> Callable:
    """Periodic SFT validation: the current policy's agent loop on `num` episodes → SR, SPL, ...
    (episodes capped at `max_steps` actions to bound its cost; not the 500-step protocol)."""
    def validate(policy) -> dict[str, float]:
        summary = evaluate_in_world(root, policy_actor(policy, retention), split, num, max_steps=max_steps)
        return {k: v for k, v in summary.items() if isinstance(v, (int, float)) and v is not None}

    return validate
