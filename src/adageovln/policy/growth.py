"""Deepen a trained policy's language model without changing what it computes (function-preserving growth).

`grow_text_layers(policy, extra)` appends `extra` decoder layers after the last one, in the VLM's
own hybrid pattern (Qwen3.5: three Gated-DeltaNet layers, then one full-attention layer), so a
4-layer `small` policy becomes 8 layers: linear ×3, full, linear ×3, full. The new layers are
initialised as a from-scratch VLM's (`build_vlm`, Mamba-2 decays in the Gated-DeltaNet layers),
except that the projections writing into the residual stream (`linear_attn.out_proj`,
`self_attn.o_proj`, `mlp.down_proj`) start at zero: each new layer is then the identity, and the
grown policy's logits equal the original's exactly. Their gradients are not zero (the output
projections see non-zero inputs), so training moves them at once.

Why: a 4-layer hybrid has one full-attention layer, the last one. Its answer position can read
the instruction and the image tokens, but no token can first combine the two and then be read:
an instruction-dependent choice of where to go needs two full-attention hops. Measured on the
session-10 policy (`docs/training.md`): swapping the instruction for another path's changes the
first two turns' action distribution by an L1 of 0.82, but after the first window only by
0.065-0.095 (`training.instruction_reliance`).
The fusion sites (layers 0-2) stay where they are.
"""

from __future__ import annotations

import copy

import torch

from adageovln.policy.config import PolicyConfig
from adageovln.policy.vlm import build_vlm, decoder_layers

# the parameters of a decoder layer that write into the residual stream
RESIDUAL_WRITERS = ("linear_attn.out_proj.weight", "self_attn.o_proj.weight", "mlp.down_proj.weight")
FULL_ATTENTION_INTERVAL = 4  # Qwen3.5: every fourth layer is full attention


def grow_text_layers(policy, extra: int):
    """A new `AdaGeoVLNPolicy` with `extra` decoder layers appended (a multiple of 4, so the
    grown VLM keeps Qwen3.5's layer pattern), sharing nothing with `policy`; the processor,
    fusion and GFM carry over. At growth the two give equal logits on any batch."""
    from adageovln.policy.modeling import AdaGeoVLNPolicy

    text = policy.config.vlm["text_config"]
    layers = int(text["num_hidden_layers"])
    if isinstance(extra, bool) or not isinstance(extra, int) or extra < FULL_ATTENTION_INTERVAL or extra % FULL_ATTENTION_INTERVAL:
        raise ValueError(f"extra layers must be a positive multiple of {FULL_ATTENTION_INTERVAL} (Qwen3.5's "
                         f"linear ×3 + full pattern), got {extra!r}")
    if "layer_types" in text or layers % FULL_ATTENTION_INTERVAL:
        raise ValueError(f"grow_text_layers needs a VLM in Qwen3.5's default pattern ({layers} layers, "
                         f"layer_types {text.get('layer_types')!r}); give it a policy built from a preset")
    vlm_dict = copy.deepcopy(policy.config.vlm)
    vlm_dict["text_config"]["num_hidden_layers"] = layers + extra
    grown_vlm = build_vlm(vlm_dict, policy.dtype)
    missing, unexpected = grown_vlm.load_state_dict(policy.vlm.state_dict(), strict=False)
    new_prefixes = tuple(f"layers.{i}." for i in range(layers, layers + extra))
    stray = [k for k in missing if not any(p in k for p in new_prefixes)]
    if unexpected or stray:
        raise RuntimeError(f"growing the VLM left weights unmatched: unexpected {unexpected[:3]}, missing {stray[:3]}")
    with torch.no_grad():
        for layer in decoder_layers(grown_vlm)[layers:]:
            for name, parameter in layer.named_parameters():
                if name in RESIDUAL_WRITERS:
                    parameter.zero_()
    config = PolicyConfig(**{**policy.config.to_dict(), "vlm": vlm_dict})
    grown = AdaGeoVLNPolicy(config, copy.deepcopy(policy.processor), vlm=grown_vlm, gfm=policy.gfm)
    grown.fusion.load_state_dict(policy.fusion.state_dict())
    return grown.train(policy.training)
