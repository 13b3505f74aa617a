"""The "room_words" sub-goal head: the language-model head's own logits of the room names.

A linear sub-goal head (`PolicyConfig.subgoal_classes`) learns its own output vectors, so what the
decision state learns about rooms stays apart from the words. With tied embeddings (the `small` and
`tiny` presets) the language-model head's row of a word *is* that word's input embedding, so
scoring the room classes with those rows instead (class c: log Σ exp over the first tokens of c's
names, " kitchen", " lounge", ...; `PolicyConfig.subgoal_words`, from the world's
`envs.world.instructions.ROOM_NAMES`) trains the state to point at
the embedding of the named room, and that embedding towards the states of the frames that show
it: the instruction's room words and the frames then live in one space, where attention can match
them. It has no parameters of its own.
"""

from __future__ import annotations

import torch
from torch import nn


def room_word_tokens(tokenizer, words: list[list[str]]) -> list[list[int]]:
    """Per class (`words[c]`: the names of room class c) the distinct first tokens of its names after a space."""
    return [list(dict.fromkeys(tokenizer.encode(" " + name)[0] for name in names)) for names in words]


class RoomWordHead(nn.Module):
    """`forward(state [N, H]) -> [N, classes]` float32: each room's log-sum-exp of the
    language-model head's logits of its name tokens (`room_word_tokens`). The head is held by
    reference (`lm_head`: a callable returning the `nn.Linear`), so its weights are not saved twice."""

    def __init__(self, lm_head, token_groups: list[list[int]]) -> None:
        super().__init__()
        self._lm_head = lm_head
        ids = sorted({t for group in token_groups for t in group})
        if len(ids) != sum(len(g) for g in token_groups):
            raise ValueError(f"room name tokens must differ between rooms, got {token_groups}")
        self.register_buffer("token_ids", torch.tensor(ids), persistent=False)
        member = torch.full((len(token_groups), len(ids)), float("-inf"))
        for c, group in enumerate(token_groups):
            for t in group:
                member[c, ids.index(t)] = 0.0
        self.register_buffer("membership", member, persistent=False)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        head = self._lm_head()
        scores = nn.functional.linear(state, head.weight[self.token_ids],
                                      None if head.bias is None else head.bias[self.token_ids]).float()
        return torch.logsumexp(scores[:, None, :] + self.membership, dim=-1)
