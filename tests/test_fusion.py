"""Fusion: grouping order, eqs. 3–5, mappings, injection sites and where hidden states change."""

from __future__ import annotations

import pytest
import torch

from adageovln.fusion import MAPPINGS, FusionBranch, FusionConfig, HierarchicalFusion, InjectionPlan, group_2x2, resolve_mapping
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.policy.vlm import decoder_layers


def test_group_2x2_order_is_row_major_groups_of_row_major_patches():
    gh, gw = 4, 6
    tokens = torch.tensor([[r, c] for r in range(gh) for c in range(gw)], dtype=torch.float32)
    grouped = group_2x2(tokens, gh, gw)
    assert grouped.shape == (gh // 2 * gw // 2, 8)
    for n in range(grouped.shape[0]):
        i, j = divmod(n, gw // 2)
        expected = [2 * i, 2 * j, 2 * i, 2 * j + 1, 2 * i + 1, 2 * j, 2 * i + 1, 2 * j + 1]
        assert grouped[n].tolist() == expected


def test_group_2x2_matches_the_vlm_merged_token_order():
    """Merged image token n (4 consecutive patches of Processor.patchify) covers GFM group n."""
    policy = AdaGeoVLNPolicy.from_preset("tiny", build_gfm=False, processor={"image_size": (64, 96)})
    pc = policy.processor.config
    gh, gw = pc.vlm_grid
    p = pc.vlm_patch_size
    image = torch.zeros(3, *pc.image_size)
    for r in range(gh):
        for c in range(gw):
            image[0, r * p : (r + 1) * p, c * p : (c + 1) * p] = (r * gw + c) / 255.0
    patches = policy.processor.patchify(image)  # normalised: (x - 0.5) / 0.5
    patch_index = torch.round(((patches[:, 0] * 0.5) + 0.5) * 255).long()
    merged = patch_index.reshape(-1, 4)
    grouped = group_2x2(torch.arange(gh * gw).float()[:, None], gh, gw).long()
    assert torch.equal(merged, grouped)


def test_group_2x2_rejects_bad_grids():
    with pytest.raises(ValueError, match="even"):
        group_2x2(torch.zeros(15, 2), 3, 5)
    with pytest.raises(ValueError, match="12 tokens"):
        group_2x2(torch.zeros(12, 2), 4, 4)


def test_named_and_explicit_mappings():
    assert resolve_mapping("hierarchical") == ((11, 0), (17, 1), (23, 2))
    assert resolve_mapping("deep_x3") == ((23, 0), (23, 1), (23, 2))
    assert resolve_mapping("single_deep") == ((23, 2),)
    assert resolve_mapping("none") == ()
    assert resolve_mapping([[5, 3], [11, 0]]) == ((5, 3), (11, 0))
    with pytest.raises(KeyError, match="hierarchical"):
        resolve_mapping("hierarchial")
    with pytest.raises(ValueError, match="repeats"):
        resolve_mapping([(11, 0), (11, 0)])
    config = FusionConfig(feature_dim=8, hidden_size=4, mapping=[[11, 0], [23, 2]])
    assert FusionConfig.from_dict(config.to_dict()).sites == ((11, 0), (23, 2))
    with pytest.raises(KeyError, match="mapping"):
        FusionConfig.from_dict({"feature_dim": 8, "hidden_size": 4, "mappng": "none"})


def test_branch_implements_equations_3_to_5():
    torch.manual_seed(1)
    branch = FusionBranch(feature_dim=6, hidden_size=5, adapter_hidden=7, gate_hidden=3, scale_init=0.7)
    with torch.no_grad():
        branch.norm.weight.uniform_(0.5, 1.5)
    g = torch.randn(2, 16, 6)
    normed = g / torch.sqrt(g.pow(2).mean(-1, keepdim=True) + 1e-6) * branch.norm.weight
    z = group_2x2(normed, 4, 4)
    lin1, lin2 = branch.adapter[0], branch.adapter[2]
    phi = torch.nn.functional.gelu(z @ lin1.weight.T + lin1.bias) @ lin2.weight.T + lin2.bias
    g1, g2 = branch.gate[0], branch.gate[2]
    gate = torch.sigmoid(torch.nn.functional.gelu(z @ g1.weight.T + g1.bias) @ g2.weight.T + g2.bias)
    expected = 0.7 * gate * phi
    assert torch.allclose(branch(g, 4, 4), expected, atol=1e-6)
    assert torch.allclose(branch.project(g, 4, 4), phi, atol=1e-6)


def test_zero_scale_is_a_no_op_but_relevance_encoder_is_informative():
    fusion = HierarchicalFusion(FusionConfig(feature_dim=8, hidden_size=6, adapter_hidden=10))
    g = {d: torch.randn(3, 16, 8) for d in (11, 17, 23)}
    deltas = fusion.deltas(g, 4, 4)
    assert set(deltas) == {0, 1, 2}
    assert all(d.shape == (3 * 4, 6) and torch.count_nonzero(d) == 0 for d in deltas.values())
    encode = fusion.relevance_encoder(4, 4)
    u = encode(g[11][0])
    assert u.shape == (4, 6) and u.dtype == torch.float32
    assert torch.allclose(u, fusion.branches["g11_l0"].project(g[11][0], 4, 4))
    assert u.abs().sum() > 0 and not u.requires_grad


def test_relevance_encoder_needs_a_depth_11_branch():
    fusion = HierarchicalFusion(FusionConfig(feature_dim=8, hidden_size=6, mapping="deep_x3"))
    with pytest.raises(ValueError, match="depth 11"):
        fusion.relevance_encoder(4, 4)


def test_deltas_report_missing_depth():
    fusion = HierarchicalFusion(FusionConfig(feature_dim=8, hidden_size=6))
    with pytest.raises(KeyError, match="depth 17"):
        fusion.deltas({11: torch.randn(1, 16, 8), 23: torch.randn(1, 16, 8)}, 4, 4)


def test_plan_rejects_wrong_token_count():
    mask = torch.zeros(1, 10, dtype=torch.bool)
    mask[0, 3:7] = True
    with pytest.raises(ValueError, match="4 image tokens"):
        InjectionPlan.from_mask(mask, {0: torch.zeros(8, 2)})


# ---------------------------------------------------------------------------- injection in the VLM
def _policy(mapping):
    torch.manual_seed(0)
    return AdaGeoVLNPolicy.from_preset("tiny", mapping, build_gfm=False, fusion={"scale_init": 1.0}).eval()


def _layer_outputs(policy, plan, embeds, positions):
    outputs = {}
    layers = decoder_layers(policy.vlm)
    with policy.fusion.inject(layers, plan):
        hooks = [
            layer.register_forward_hook(lambda m, a, o, i=i: outputs.__setitem__(i, o.detach().clone()))
            for i, layer in enumerate(layers)
        ]
        hooked = {i for i, layer in enumerate(layers) if len(layer._forward_hooks) > 1}
        try:
            policy.vlm(inputs_embeds=embeds, position_ids=positions)
        finally:
            for h in hooks:
                h.remove()
    return outputs, hooked


def _prompt_inputs(policy, num_history=2):
    prompt = policy.processor.encode_prompt("Go to the kitchen and stop.", num_history)
    ids = prompt.input_ids[None]
    mask = ids == policy.processor.image_token_id
    n = num_history + 1
    images = torch.randn(n * policy.processor.config.tokens_per_image, 64)
    embeds = policy.embed_tokens(ids).masked_scatter(mask[..., None], images)
    geometry = {d: torch.randn(n, 16, 64) for d in (11, 17, 23)}
    plan = InjectionPlan.from_mask(mask, policy.fusion_deltas(geometry))
    return embeds, policy.position_ids(ids), mask[0], plan


@torch.no_grad()
def test_hook_changes_only_image_rows_of_target_layers_and_downstream():
    policy = _policy("hierarchical")
    embeds, positions, mask, plan = _prompt_inputs(policy)
    base, _ = _layer_outputs(policy, None, embeds, positions)
    fused, hooked = _layer_outputs(policy, plan, embeds, positions)
    assert hooked == {0, 1, 2}
    first_image = int(mask.nonzero()[0])
    diff = {i: (fused[i] - base[i]).abs()[0].amax(-1) for i in base}
    # layer 0 is the first target: exactly the image rows change, text rows do not
    assert bool((diff[0][mask] > 0).all()) and float(diff[0][~mask].max()) == 0.0
    for i in (1, 2, 3):
        # text before the first image is never touched; text after it changes downstream
        assert float(diff[i][:first_image].max()) == 0.0
        text_after = (~mask) & (torch.arange(mask.numel()) > first_image)
        assert float(diff[i][text_after].max()) > 0.0


@pytest.mark.parametrize("mapping", [*MAPPINGS, ((17, 3),), ((11, 1), (23, 1))])
@torch.no_grad()
def test_each_mapping_injects_at_the_layers_it_names(mapping):
    policy = _policy(mapping)
    embeds, positions, mask, plan = _prompt_inputs(policy)
    layers = sorted({k for _, k in resolve_mapping(mapping)})
    assert sorted(plan.deltas) == layers
    base, _ = _layer_outputs(policy, None, embeds, positions)
    fused, hooked = _layer_outputs(policy, plan, embeds, positions)
    assert hooked == set(layers)
    changed = [i for i in base if not torch.equal(base[i], fused[i])]
    if not layers:
        assert changed == []
        return
    first = layers[0]
    assert changed == list(range(first, len(base)))
    diff = (fused[first] - base[first]).abs()[0].amax(-1)
    assert float(diff[~mask].max()) == 0.0 and bool((diff[mask] > 0).all())


def test_mapping_beyond_the_vlm_is_an_error():
    with pytest.raises(ValueError, match="beyond"):
        AdaGeoVLNPolicy.from_preset("tiny", ((23, 9),), build_gfm=False)
