"""Function-preserving growth of the language model (`grow-policy`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from adageovln.policy import AdaGeoVLNPolicy
from adageovln.policy.growth import grow_text_layers

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _policy():
    torch.manual_seed(0)
    return AdaGeoVLNPolicy.from_preset(
        "tiny", processor={"prompt_mode": "dialogue", "window_turns": 3, "num_history": 1},
        fusion={"scale_init": 0.5}, corpus=["walk to the sofa and stop.", "turn left at the red rug."],
    )


def _batch(policy):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8) for _ in range(4)]
    pixels = torch.cat([policy.processor.preprocess(f)[1] for f in frames])
    example = {"instruction": "walk to the sofa and stop.", "num_history": 1, "pixel_values": pixels,
               "geometry": _features(policy, frames), "turns": [[1], [2], [0]]}
    return policy.make_batch([example, {**example, "instruction": "turn left at the red rug.", "turns": [[3], [1], [1]]}])


def _features(policy, frames):
    stream = torch.stack([policy.processor.preprocess(f)[0] for f in frames])
    features = policy.geometry_features(stream)
    return {d: features[d] for d in policy.fusion.config.depths}


def _hooked(policy, batch):
    """(lm_head logits, loss) of one forward without gradients."""
    captured = {}
    handle = policy.vlm.lm_head.register_forward_hook(lambda m, i, o: captured.setdefault("logits", o))
    try:
        with torch.no_grad():
            loss = policy(batch)
    finally:
        handle.remove()
    return captured["logits"], loss


def test_grown_policy_computes_the_same_logits_and_keeps_the_hybrid_pattern(tmp_path):
    policy = _policy()
    batch = _batch(policy)
    before, loss_before = _hooked(policy.eval(), batch)
    grown = grow_text_layers(policy, 4)
    assert grown.vlm.config.text_config.layer_types == ["linear_attention"] * 3 + ["full_attention"] + \
        ["linear_attention"] * 3 + ["full_attention"]
    after, loss_after = _hooked(grown.eval(), batch)
    torch.testing.assert_close(after, before, rtol=0, atol=1e-6)
    assert float(loss_after) == pytest.approx(float(loss_before), abs=1e-6)
    # the copy is independent: training the grown policy leaves the original as it was
    assert all(p.data_ptr() != q.data_ptr() for p, q in zip(grown.vlm.parameters(), policy.vlm.parameters()))
    # saved and reloaded, it is the same 8-layer policy
    grown.save_pretrained(tmp_path / "grown")
    reloaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "grown")
    assert reloaded.config.vlm["text_config"]["num_hidden_layers"] == 8
    torch.testing.assert_close(_hooked(reloaded.eval(), batch)[0], before, rtol=0, atol=1e-6)


def test_new_layers_start_as_identity_but_receive_gradients():
    grown = grow_text_layers(_policy(), 4).train()
    layers = grown.vlm.model.language_model.layers
    for layer in layers[4:]:
        writer = layer.self_attn.o_proj if hasattr(layer, "self_attn") else layer.linear_attn.out_proj
        assert not writer.weight.any()
        assert not layer.mlp.down_proj.weight.any()
    # the new linear-attention layers get Mamba-2 decays, not transformers' default dt_bias = 1
    assert bool((layers[4].linear_attn.dt_bias < 0).all())
    grown(_batch(grown)).backward()
    for layer in layers[4:]:
        assert layer.mlp.down_proj.weight.grad.any()


@pytest.mark.parametrize("extra", [0, 3, -4, 2.0, True])
def test_growth_needs_whole_blocks_of_the_qwen_pattern(extra):
    with pytest.raises(ValueError, match="multiple of 4"):
        grow_text_layers(_policy(), extra)
