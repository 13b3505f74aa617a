"""Validation during SFT: the current policy's rollouts in the built-in world, and the validator
that combines them with the held-out teacher-forced one (`sft.held_out_validator`)."""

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


def sft_validator(val_data=None, val_cache=None, val_episodes=None, val_split: str = "val_unseen",
                  val_num: int = 4) -> Callable | None:
    """`validate(policy) -> metrics` of `train --val-every`: the held-out trajectories' teacher-forced
    metrics (`val_data`, its feature cache `val_cache`) and/or the world rollouts on `val_num`
    episodes of `val_episodes`' `val_split`, merged into one dict; None when neither is given."""
    validators = []
    if val_data:
        from adageovln.training.sft import held_out_validator

        validators.append(held_out_validator(val_data, val_cache))
    if val_episodes:
        validators.append(world_validator(val_episodes, val_split, val_num))
    if not validators:
        return None
    return lambda policy: {k: v for check in validators for k, v in check(policy).items()}
