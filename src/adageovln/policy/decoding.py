"""Choosing the actions at the answer position of a VLM pass (`AdaGeoVLNPolicy.decide_turn`).

By default (`score_actions`) the policy *scores the action vocabulary* instead of generating free
text: greedy decoding restricted to the action trie of the processor (each of the k answer
positions chooses among the four actions' token sequences). With single-token actions (the
compact vocabulary; Qwen3.5 arrows and STOP) each action costs one forward pass, the first one
being the prompt pass itself; multi-token words (Qwen3.5 `TURN_LEFT` = `TURN`+`_LEFT`) need one
extra single-token step where candidates share a prefix. This equals free greedy generation
followed by `parse_actions` whenever the model's greedy output is a valid action sequence, and
never produces unparseable text. `generate` (`decoding="generate"`) is free greedy text + the
parser. Both continue the prompt through a `DecodeState` (its text and M-RoPE positions) and
return a `Decision`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from adageovln.constants import STOP


@dataclass
class Decision:
    """Actions of one VLM call and how they were obtained."""

    actions: list[int]
    text: str
    forward_passes: int
    first_logits: torch.Tensor  # [4] float32: logit of each action's first token at the first answer position
    # [classes] float32: the policy's sub-goal head's softmax at the first answer position (None without a head)
    subgoal_probs: torch.Tensor | None = None


class DecodeState:
    """Feeds chosen tokens after the prompt, continuing its text and M-RoPE positions."""

    def __init__(self, policy, cache, text_pos: int, rope_pos: int) -> None:
        self.policy = policy
        self.cache = cache
        self.text_pos = text_pos
        self.rope_pos = rope_pos
        self.passes = 1

    def feed(self, tokens: list[int]) -> torch.Tensor:
        n = len(tokens)
        device = self.policy.device
        ids = torch.tensor([tokens], device=device)
        text = torch.arange(self.text_pos, self.text_pos + n, device=device)
        rope = torch.arange(self.rope_pos, self.rope_pos + n, device=device)
        positions = torch.stack([text, rope, rope, rope])[:, None]
        out = self.policy.language_model(self.policy.embed_tokens(ids), positions, cache=self.cache, logits_to_keep=1)
        self.text_pos += n
        self.rope_pos += n
        self.passes += 1
        return out.logits[0, -1]


def first_logits(processor, logits: torch.Tensor) -> torch.Tensor:
    """`logits [V]` at the first answer position → `float32 [4]`: each action's first token, by action id."""
    return logits[[p[0] for p in processor.action_pieces(0)]].float().cpu()


def score_actions(processor, logits: torch.Tensor, state: DecodeState, ruled_out: tuple[int, ...] = ()) -> Decision:
    """Greedy decoding restricted to the action trie: each of the k answer positions chooses among
    the actions' token sequences, chosen tokens fed through `state`. `ruled_out`: action ids the
    first position may not choose; STOP among them is ruled out at every position (a call that
    may not stop may not end its chunk with a STOP either)."""
    first = first_logits(processor, logits)
    actions: list[int] = []
    pending: list[int] = []
    for position in range(processor.config.actions_per_call):
        pieces = processor.action_pieces(position)
        alive = [a for a in range(len(pieces)) if a not in ruled_out or (position > 0 and a != STOP)]
        depth = 0
        while len(alive) > 1:
            if pending:
                logits = state.feed(pending)
                pending = []
            options = sorted({pieces[a][depth] for a in alive})
            best = max(options, key=lambda token: float(logits[token]))
            alive = [a for a in alive if pieces[a][depth] == best]
            pending.append(best)
            depth += 1
        actions.append(alive[0])
        pending.extend(pieces[alive[0]][depth:])
    return Decision(actions, processor.actions_text(actions), state.passes, first)


def generate(processor, logits: torch.Tensor, state: DecodeState, max_new_tokens: int = 24) -> Decision:
    """Free greedy text up to `<|im_end|>` (at most `max_new_tokens` tokens), parsed into actions."""
    first = first_logits(processor, logits)
    tokens: list[int] = []
    for _ in range(max_new_tokens):
        token = int(logits.argmax())
        if token == processor.im_end_id:
            break
        tokens.append(token)
        logits = state.feed([token])
    text = processor.tokenizer.decode(tokens)
    return Decision(processor.parse(text), text, state.passes, first)
