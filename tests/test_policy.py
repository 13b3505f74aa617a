"""Policy: gradients, loss masking, cached streaming prompts, action scoring, presets, save/load."""

from __future__ import annotations

import json

import pytest
import torch

from adageovln.fusion import HierarchicalFusion
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.policy.processor import ACTION_ARROWS, ACTION_WORDS
from adageovln.policy.tokenizer import QwenVocabTokenizer, build_compact_tokenizer
from adageovln.policy.vlm import mrope_axis_frequencies, vlm_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _frames(n, size=(56, 56), seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, *size, generator=g)


def _example(policy, instruction, num_history, actions, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgbs = [torch.randint(0, 256, (48, 64, 3), dtype=torch.uint8, generator=g) for _ in range(num_history + 1)]
    frames, pixels = zip(*(policy.processor.preprocess(r) for r in rgbs))
    return {
        "instruction": instruction,
        "num_history": num_history,
        "actions": actions,
        "pixel_values": torch.cat(pixels),
        "geometry": policy.geometry_features(torch.stack(frames)),
    }


def test_gradients_reach_fusion_and_vlm_but_never_the_gfm():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 0.5}).train()
    gfm_params = list(policy.gfm.parameters())
    assert gfm_params and not any(p.requires_grad for p in gfm_params)
    trainable = {id(p) for p in policy.trainable_parameters()}
    assert not trainable & {id(p) for p in gfm_params}
    assert not any(k.startswith("gfm") or "aggregator" in k for k in policy.state_dict())
    assert not policy.gfm.training
    batch = policy.make_batch(
        [_example(policy, "Walk to the sofa.", 3, [1], seed=1), _example(policy, "Turn left and stop.", 0, [2], seed=2)]
    )
    loss = policy(batch)
    loss.backward()
    assert torch.isfinite(loss)
    for name, p in policy.fusion.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for module in (policy.vlm.model.visual, policy.vlm.model.language_model.layers[0], policy.vlm.model.language_model.layers[3]):
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0
    assert all(p.grad is None for p in gfm_params)


def test_zero_initial_scale_trains_the_scale_first():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny").train()
    batch = policy.make_batch([_example(policy, "Walk to the sofa.", 2, [1])])
    policy(batch).backward()
    for key, branch in policy.fusion.branches.items():
        assert float(branch.scale.grad.abs()) > 0, key
        assert float(branch.adapter[2].weight.grad.abs().sum()) == 0.0


def test_loss_is_on_action_tokens_only():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0})
    example = _example(policy, "Go up the stairs.", 2, [3])
    batch = policy.make_batch([example])
    answer = policy.processor.encode_actions([3])
    labelled = (batch["labels"][0] != -100).nonzero().flatten().tolist()
    assert batch["labels"][0, labelled].tolist() == answer and labelled[-1] == batch["input_ids"].shape[1] - 1
    with torch.no_grad():
        loss = policy(batch)
        ids = batch["input_ids"]
        embeds = policy.embed_tokens(ids)
        mask = ids == policy.processor.image_token_id
        embeds = embeds.masked_scatter(mask[..., None], policy.encode_images(batch["pixel_values"], 3))
        from adageovln.fusion import InjectionPlan

        plan = InjectionPlan.from_mask(mask, policy.fusion_deltas(batch["geometry"]))
        logits = policy.language_model(embeds, policy.position_ids(ids), plan=plan).logits[0]
        logp = torch.log_softmax(logits.float(), -1)
        manual = -torch.stack([logp[i - 1, ids[0, i]] for i in labelled]).mean()
    assert torch.allclose(loss, manual, atol=1e-5)


@torch.no_grad()
def test_prefix_cache_and_chunked_prompt_match_the_full_prompt():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0}).eval()
    example = _example(policy, "Walk past the bed and stop at the window.", 4, [0])
    prompt = policy.processor.encode_prompt("Walk past the bed and stop at the window.", 4)
    images = policy.encode_images(example["pixel_values"], 5)
    deltas = policy.fusion_deltas(example["geometry"])
    cache = policy.prefill_prefix(prompt)
    full = policy.decide(prompt, images, deltas)
    cached = policy.decide(prompt, images, deltas, prefix_cache=cache)
    again = policy.decide(prompt, images, deltas, prefix_cache=cache)  # the prefix cache is not consumed
    assert torch.allclose(full.first_logits, cached.first_logits, atol=1e-5)
    assert torch.equal(cached.first_logits, again.first_logits)
    no_geometry = policy.decide(prompt, images, {k: torch.zeros_like(v) for k, v in deltas.items()})
    assert not torch.allclose(full.first_logits, no_geometry.first_logits)


@torch.no_grad()
def test_scoring_equals_constrained_greedy_over_multi_token_actions():
    """Real Qwen3.5 vocabulary (TURN_LEFT = TURN + _LEFT), k = 3: the cached trie scorer picks what
    a from-scratch greedy decoder restricted to valid action continuations picks."""
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset(
        "tiny", tokenizer=QwenVocabTokenizer(), build_gfm=False, processor={"actions_per_call": 3}, fusion={"scale_init": 1.0}
    ).eval()
    processor = policy.processor
    prompt = processor.encode_prompt("Turn right and walk to the door.", 1)
    images = torch.randn(2 * processor.config.tokens_per_image, 64)
    deltas = policy.fusion_deltas({d: torch.randn(2, 16, 64) for d in (11, 17, 23)})
    decision = policy.decide(prompt, images, deltas)

    def logits_after(tokens):
        ids = torch.cat([prompt.input_ids, torch.tensor(tokens, dtype=torch.long)])[None]
        mask = ids == processor.image_token_id
        embeds = policy.embed_tokens(ids).masked_scatter(mask[..., None], images)
        from adageovln.fusion import InjectionPlan

        plan = InjectionPlan.from_mask(mask, deltas)
        return policy.language_model(embeds, policy.position_ids(ids), plan=plan).logits[0, -1]

    tokens, actions = [], []
    for position in range(3):
        pieces = processor.action_pieces(position)
        chosen = []
        while True:
            alive = [a for a, p in enumerate(pieces) if list(p[: len(chosen)]) == chosen]
            if len(alive) == 1:
                break
            logits = logits_after(tokens + chosen)
            allowed = {pieces[a][len(chosen)] for a in alive}
            chosen.append(max(allowed, key=lambda t: float(logits[t])))
        actions.append(alive[0])
        tokens += list(pieces[alive[0]])
    assert decision.actions == actions
    assert processor.parse(decision.text) == actions


def test_full_preset_dimensions():
    config = vlm_config("full")
    text = config["text_config"]
    assert (text["hidden_size"], text["num_hidden_layers"], text["vocab_size"]) == (2560, 32, 248320)
    from transformers import Qwen3_5Config

    hf = Qwen3_5Config(**config)
    assert hf.text_config.layer_types[:4] == ["linear_attention"] * 3 + ["full_attention"]
    assert hf.vision_config.out_hidden_size == 2560
    from adageovln.fusion import FusionConfig

    with torch.device("meta"):
        fusion = HierarchicalFusion(FusionConfig(feature_dim=2048, hidden_size=2560, adapter_hidden=4096))
    branch = fusion.branches["g11_l0"]
    assert tuple(branch.adapter[0].weight.shape) == (4096, 8192)
    assert tuple(branch.adapter[2].weight.shape) == (2560, 4096)
    assert tuple(branch.gate[0].weight.shape) == (2048, 8192) and tuple(branch.gate[2].weight.shape) == (1, 2048)
    assert sorted(fusion.branches) == ["g11_l0", "g17_l1", "g23_l2"]


@pytest.mark.parametrize("preset", ["small", "full"])
def test_mrope_axis_frequencies_match_the_rotary_embedding(preset):
    """The helper's per-axis rotations equal the angles transformers' rotary embedding applies when
    only the image column (W) or only the row (H) advances by one."""
    from transformers import Qwen3_5Config
    from transformers.models.qwen3_5.modeling_qwen3_5 import Qwen3_5TextRotaryEmbedding

    tokenizer = build_compact_tokenizer(["walk to the door"]) if preset != "full" else None
    text = vlm_config(preset, tokenizer)["text_config"]
    rotary = Qwen3_5TextRotaryEmbedding(Qwen3_5Config(**vlm_config(preset, tokenizer)).text_config)
    expected = mrope_axis_frequencies(text)
    x = torch.zeros(1, 1, 8)
    for axis, name in ((1, "h"), (2, "w")):
        positions = torch.zeros(3, 1, 2, dtype=torch.long)
        positions[axis, 0, 1] = 1
        cos, sin = rotary(x, positions)
        half = cos.shape[-1] // 2
        angle = torch.atan2(sin[0, 1, :half], cos[0, 1, :half])
        moved = sorted((float(a) for a in angle if abs(float(a)) > 1e-9), reverse=True)
        assert moved == pytest.approx(expected[name], rel=1e-5)


def test_full_preset_resolves_neighbouring_image_columns():
    assert max(mrope_axis_frequencies(vlm_config("full")["text_config"])["w"]) == pytest.approx(1e7 ** (-4 / 64))  # pair 2 of 32


def test_builds_from_a_local_hugging_face_folder(tmp_path):
    torch.manual_seed(0)
    tokenizer = build_compact_tokenizer([], 512, reserved=(*ACTION_WORDS, *ACTION_ARROWS))
    source = AdaGeoVLNPolicy.from_preset("tiny", tokenizer=tokenizer, build_gfm=False)
    source.vlm.save_pretrained(tmp_path / "qwen")
    tokenizer.save(tmp_path / "qwen")
    (tmp_path / "qwen" / "tokenizer_config.json").unlink()  # a bare HF folder: tokenizer.json only
    policy = AdaGeoVLNPolicy.from_preset(
        "full", vlm_path=tmp_path / "qwen", build_gfm=False, processor={"image_size": (64, 64)}, dtype="float32"
    )
    assert policy.config.vlm_preset == "custom"
    for (name, a), (_, b) in zip(source.vlm.state_dict().items(), policy.vlm.state_dict().items()):
        assert torch.equal(a, b), name
    assert policy.fusion.config.adapter_hidden == 4096 and policy.fusion.config.feature_dim == 2048


def test_save_load_round_trip_and_strict_loading(tmp_path):
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", "deep_x3", fusion={"scale_init": 0.3}, processor={"action_style": "arrows"})
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config == policy.config and loaded.processor.config == policy.processor.config
    for (name, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    for (name, a), (_, b) in zip(policy.gfm.state_dict().items(), loaded.gfm.state_dict().items()):
        assert torch.equal(a, b), name

    config = json.loads((tmp_path / "ckpt" / "config.json").read_text())
    config["fusoin"] = config.pop("fusion")
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps(config))
    with pytest.raises(KeyError, match="fusion"):
        AdaGeoVLNPolicy.from_pretrained(tmp_path / "ckpt")
    (tmp_path / "ckpt" / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        AdaGeoVLNPolicy.from_pretrained(tmp_path / "ckpt")


def test_weights_that_do_not_match_the_config_are_an_error(tmp_path):
    torch.manual_seed(0)
    AdaGeoVLNPolicy.from_preset("tiny", "single_deep").save_pretrained(tmp_path / "a")
    AdaGeoVLNPolicy.from_preset("tiny", "hierarchical").save_pretrained(tmp_path / "b")
    (tmp_path / "b" / "model.safetensors").replace(tmp_path / "a" / "model.safetensors")
    with pytest.raises(ValueError, match="does not match config.json"):
        AdaGeoVLNPolicy.from_pretrained(tmp_path / "a")


def test_geometry_of_the_wrong_grid_is_an_error():
    policy = AdaGeoVLNPolicy.from_preset("tiny", build_gfm=False)
    with pytest.raises(ValueError, match=r"4x4 patch grid"):
        policy.fusion_deltas({d: torch.randn(1, 20, 64) for d in (11, 17, 23)})


@torch.no_grad()
def test_free_generation_goes_through_the_parser():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", build_gfm=False, processor={"actions_per_call": 2}).eval()
    prompt = policy.processor.encode_prompt("Stop.", 0)
    images = torch.randn(policy.processor.config.tokens_per_image, 64)
    deltas = policy.fusion_deltas({d: torch.randn(1, 16, 64) for d in (11, 17, 23)})
    decision = policy.decide(prompt, images, deltas, decoding="generate")
    assert decision.actions == policy.processor.parse(decision.text)
    assert 1 <= len(decision.actions) <= 2 and decision.forward_passes >= 1
    with pytest.raises(ValueError, match="decoding"):
        policy.decide(prompt, images, deltas, decoding="beam")


@pytest.mark.parametrize("preset,text_layers", [("tiny", "hybrid"), ("small", "hybrid"), ("small", "full_attention"),
                                                        ("small", "linear_first")])
def test_from_scratch_answer_state_reads_frames_and_instruction_after_each_fusion_layer(preset, text_layers):
    from adageovln.policy.diagnostics import answer_state_spread

    torch.manual_seed(0)
    instructions = ["Walk into the kitchen and stop by the fridge.", "Turn left, go down the hallway and wait at the sofa.",
                    "Exit the bedroom and stop at the sink.", "Go past the table into the living room."]
    policy = AdaGeoVLNPolicy.from_preset(preset, corpus=instructions, text_layers=text_layers)
    examples = [_example(policy, instructions[i % 4], 2, [1], seed=10 + i) for i in range(8)]
    spread = answer_state_spread(policy, examples)
    assert len(spread) == len(policy.vlm.model.language_model.layers)
    assert min(spread[:3]) > 1e-2, spread
    # the same prompt twice has no spread: the measure compares prompts, not noise
    same = answer_state_spread(policy, [examples[0], examples[0]])
    assert max(same) < 1e-6


def test_linear_attention_decay_starts_in_the_mamba2_range():
    import torch.nn.functional as F

    from adageovln.policy.vlm import LINEAR_ATTENTION_A_RANGE, LINEAR_ATTENTION_DT_RANGE

    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("small", corpus=["go to the kitchen."])
    layers = [m for m in policy.modules() if hasattr(m, "dt_bias") and hasattr(m, "A_log")]
    assert len(layers) == 3  # Qwen3.5's hybrid pattern: layers 0-2 linear attention, layer 3 full
    for layer in layers:
        dt = F.softplus(layer.dt_bias.detach().double())
        assert LINEAR_ATTENTION_DT_RANGE[0] * 0.999 <= float(dt.min()) and float(dt.max()) <= LINEAR_ATTENTION_DT_RANGE[1] * 1.001
        a = layer.A_log.detach().double().exp()
        assert LINEAR_ATTENTION_A_RANGE[0] <= float(a.min()) and float(a.max()) <= LINEAR_ATTENTION_A_RANGE[1]


@pytest.mark.parametrize("text_layers,expected", [
    ("linear_first", ["linear_attention", "full_attention", "full_attention", "full_attention"]),
    ("alternating", ["linear_attention", "full_attention", "linear_attention", "full_attention"]),
])
def test_mixed_decoder_patterns_build_their_layers_with_the_mamba2_decay(tmp_path, text_layers, expected):
    from adageovln.policy.vlm import LINEAR_ATTENTION_A_RANGE, text_layer_types

    assert text_layer_types(text_layers, 8) == expected * 2  # the unit repeats over deeper decoders
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("small", corpus=["go to the kitchen."], text_layers=text_layers)
    layers = policy.vlm.model.language_model.layers
    assert policy.vlm.config.text_config.layer_types == expected
    linear = [i for i, layer in enumerate(layers) if hasattr(layer, "linear_attn")]
    assert linear == [i for i, kind in enumerate(expected) if kind == "linear_attention"]
    for i in linear:
        a = layers[i].linear_attn.A_log.detach().double().exp()
        assert LINEAR_ATTENTION_A_RANGE[0] <= float(a.min()) and float(a.max()) <= LINEAR_ATTENTION_A_RANGE[1]
    policy.save_pretrained(tmp_path / "p")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "p")
    assert loaded.vlm.config.text_config.layer_types == expected


def test_an_unknown_decoder_pattern_is_refused_with_the_names():
    from adageovln.policy.vlm import text_layer_types

    with pytest.raises(ValueError, match="linear_first"):
        text_layer_types("mostly_linear", 4)


def test_an_all_full_attention_decoder_has_no_gated_deltanet_and_survives_a_round_trip(tmp_path):
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", corpus=["go to the kitchen."], text_layers="full_attention").eval()
    layers = policy.vlm.model.language_model.layers
    assert policy.vlm.config.text_config.layer_types == ["full_attention"] * len(layers)
    assert all(hasattr(layer, "self_attn") and not hasattr(layer, "linear_attn") for layer in layers)
    assert not [m for m in policy.modules() if hasattr(m, "dt_bias")]
    hybrid = AdaGeoVLNPolicy.from_preset("tiny", corpus=["go to the kitchen."])
    assert sum(hasattr(layer, "linear_attn") for layer in hybrid.vlm.model.language_model.layers) == 3
    batch = policy.make_batch([_example(policy, "go to the kitchen.", 1, [1], seed=3)])
    with torch.no_grad():
        before = policy(batch)
    policy.save_pretrained(tmp_path / "fa")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "fa").eval()
    assert loaded.vlm.config.text_config.layer_types == ["full_attention"] * len(layers)
    with torch.no_grad():
        assert torch.allclose(loaded(batch), before, atol=1e-6)


def test_a_layer_pattern_is_checked_by_name_and_kept_off_loaded_vlms(tmp_path):
    with pytest.raises(ValueError, match="text_layers must be one of"):
        AdaGeoVLNPolicy.from_preset("tiny", text_layers="linear")
    with pytest.raises(ValueError, match="keeps its own layers"):
        AdaGeoVLNPolicy.from_preset("full", vlm_path=tmp_path, text_layers="full_attention")
