"""Can the VLM read its prompt? The spread of the answer position's state across prompts.

A decoder layer whose output at the answer position (the last prompt token, where the first
action is predicted) is the same for prompts with different frames and instructions passes
nothing of them on: the layers above it attend with a fixed query, and the fusion deltas at
the image tokens reach the decision only through that fixed average. `answer_state_spread`
measures this per layer, on an untrained or a trained policy.
"""

from __future__ import annotations

import torch

from adageovln.policy.vlm import decoder_layers


def answer_state_spread(policy, examples: list[dict]) -> list[float]:
    """Per decoder layer: mean_i ‖h_i − h̄‖ / mean_i ‖h_i‖ over the examples' answer positions.

    `examples`: at least 2 training examples of `AdaGeoVLNPolicy.make_batch` (they should differ
    in frames and instruction); `h_i: [D]` is layer k's output at example i's last prompt token.
    0 means the layer's answer state ignores everything that differs between the prompts.
    Returns one float per decoder layer, layer 0 first.
    """
    if len(examples) < 2:
        raise ValueError(f"answer_state_spread needs at least 2 examples to compare, got {len(examples)}")
    batch = policy.make_batch(examples)
    states: dict[int, torch.Tensor] = {}

    def keep(k):
        def hook(module, inputs, output):
            states[k] = (output[0] if isinstance(output, tuple) else output).detach()
        return hook

    hooks = [layer.register_forward_hook(keep(k)) for k, layer in enumerate(decoder_layers(policy.vlm))]
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            policy(batch)
    finally:
        for handle in hooks:
            handle.remove()
        policy.train(was_training)
    answer = (batch["labels"] != -100).int().argmax(dim=1) - 1
    rows = torch.arange(len(examples))
    spread = []
    for k in sorted(states):
        h = states[k][rows, answer.to(states[k].device)].double()
        spread.append(float((h - h.mean(0)).norm(dim=1).mean() / h.norm(dim=1).mean()))
    return spread
