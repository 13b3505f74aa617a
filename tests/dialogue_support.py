"""Shared piece of the dialogue-window tests: the training path's per-turn action scores."""

from __future__ import annotations

import torch

from adageovln.training.sft import LogitsCapture, turn_action_scores


def teacher_forced_scores(policy, examples: list[dict]) -> torch.Tensor:
    """`[turns, 4]`: the first answer token's logits over the four actions at every turn of
    `examples` (`make_batch` examples), from one teacher-forced forward of the training path."""
    capture = LogitsCapture(policy.vlm.lm_head)
    try:
        with torch.no_grad():
            batch = policy.make_batch(examples)
            policy(batch)
        first = torch.tensor([p[0] for p in policy.processor.action_pieces(0)])
        return turn_action_scores(capture.logits, batch["answer_turns"], first)
    finally:
        capture.close()
