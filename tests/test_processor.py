"""Processor: action parser, action encoding, prompt layout, image alignment and preprocessing, io."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from adageovln.constants import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from adageovln.policy import Processor, ProcessorConfig, parse_actions, sample_history
from adageovln.policy.processor import ACTION_ARROWS, ACTION_WORDS
from adageovln.policy.tokenizer import QwenVocabTokenizer, build_compact_tokenizer
from adageovln.policy.vlm import check_token_ids, vlm_config


@pytest.fixture(scope="module")
def compact():
    return build_compact_tokenizer(["Walk past the sofa."], 512, reserved=(*ACTION_WORDS, *ACTION_ARROWS))


@pytest.fixture(scope="module")
def qwen():
    return QwenVocabTokenizer()


def test_parser_reads_both_styles_and_falls_back_to_stop():
    assert parse_actions("↑↑←→") == [MOVE_FORWARD, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT]
    assert parse_actions("↑ ← STOP") == [MOVE_FORWARD, TURN_LEFT, STOP]
    assert parse_actions("MOVE_FORWARD") == [MOVE_FORWARD]
    assert parse_actions("TURN_LEFT TURN_RIGHT, then STOP.") == [TURN_LEFT, TURN_RIGHT, STOP]
    assert parse_actions("MOVE FORWARD then TURN LEFT") == [MOVE_FORWARD, TURN_LEFT]
    assert parse_actions("↑ MOVE_FORWARD ←") == [MOVE_FORWARD, MOVE_FORWARD, TURN_LEFT]
    assert parse_actions("↑↑←→", k=2) == [MOVE_FORWARD, MOVE_FORWARD]
    for garbage in ("", "I am not sure.", "move forward", "\n\n", "左转"):
        assert parse_actions(garbage) == [STOP]


@pytest.mark.parametrize("style", ["words", "arrows"])
@pytest.mark.parametrize("k", [1, 4])
@pytest.mark.parametrize("vocab", ["compact", "qwen"])
def test_encoded_answers_decode_and_parse_back(style, k, vocab, compact, qwen):
    tokenizer = compact if vocab == "compact" else qwen
    processor = Processor(ProcessorConfig(action_style=style, actions_per_call=k), tokenizer)
    rng = np.random.default_rng(k)
    for _ in range(5):
        actions = rng.integers(0, 4, size=k).tolist()
        ids = processor.encode_actions(actions)
        assert ids[-1] == processor.im_end_id
        assert processor.parse(tokenizer.decode(ids)) == actions
        assert processor.parse(processor.actions_text(actions)) == actions
    with pytest.raises(ValueError, match="0..3"):
        processor.encode_actions([4])


def test_qwen_words_share_a_prefix_but_are_prefix_free(qwen):
    processor = Processor(ProcessorConfig(action_style="words"), qwen)
    pieces = processor.action_pieces(0)
    assert pieces[TURN_LEFT][0] == pieces[TURN_RIGHT][0] and len(pieces[TURN_LEFT]) == 2
    arrows = Processor(ProcessorConfig(action_style="arrows"), qwen)
    assert all(len(p) == 1 for p in arrows.action_pieces(0))


def test_compact_vocabulary_has_single_token_actions_and_is_deterministic(compact):
    again = build_compact_tokenizer(["Walk past the sofa."], 512, reserved=(*ACTION_WORDS, *ACTION_ARROWS))
    text = "Walk into the bedroom, turn left and stop. MOVE_FORWARD ↑"
    assert compact.encode(text) == again.encode(text)
    assert compact.decode(compact.encode(text)) == text
    processor = Processor(ProcessorConfig(), compact)
    assert all(len(p) == 1 for p in processor.action_pieces(0))


@pytest.mark.parametrize("vocab", ["compact", "qwen"])
def test_prompt_layout(vocab, compact, qwen):
    tokenizer = compact if vocab == "compact" else qwen
    processor = Processor(ProcessorConfig(image_size=(64, 96), num_history=8), tokenizer)
    tpi = processor.config.tokens_per_image
    assert tpi == 2 * 3
    prompts = [processor.encode_prompt("Walk to the door and stop.", n) for n in (0, 1, 5)]
    for n, prompt in zip((0, 1, 5), prompts):
        assert int(prompt.image_mask.sum()) == (n + 1) * tpi and prompt.num_images == n + 1
        assert not bool(prompt.image_mask[: prompt.prefix_len].any())
        ids = prompt.input_ids.tolist()
        assert ids.count(processor.vision_start_id) == n + 1 == ids.count(processor.vision_end_id)
    # the prefix does not depend on the frames
    prefixes = {tuple(p.input_ids[: p.prefix_len].tolist()) for p in prompts}
    assert len(prefixes) == 1
    text = tokenizer.decode(prompts[0].input_ids.tolist())
    assert "Walk to the door and stop." in text and "historical" not in text
    assert text.endswith("<|im_start|>assistant\n")
    assert "historical observations" in tokenizer.decode(prompts[1].input_ids.tolist())
    with pytest.raises(ValueError, match="empty"):
        processor.encode_prompt("  ", 0)


def test_real_vocabulary_ids_match_the_full_vlm(qwen):
    check_token_ids(vlm_config("full"), qwen)
    processor = Processor(ProcessorConfig(image_size=(448, 576)), qwen)
    assert processor.image_token_id == 248056


def test_gfm_size_is_aligned_and_mismatches_name_the_fix():
    config = ProcessorConfig(image_size=(448, 576))
    assert config.vlm_grid == (28, 36)
    assert config.gfm_image_size == (392, 504)
    assert config.tokens_per_image == 14 * 18
    with pytest.raises(ValueError, match=r"gfm_image_size=\(392, 504\) for this.*image_size=\(448, 608\) with gfm_image_size=\(392, 532\)"):
        ProcessorConfig(image_size=(448, 576), gfm_image_size=(392, 518))
    with pytest.raises(ValueError, match="multiples of 32"):
        ProcessorConfig(image_size=(480, 640 + 16))


def test_preprocess_shapes_ranges_and_bad_input(compact):
    processor = Processor(ProcessorConfig(image_size=(64, 96)), compact)
    rgb = np.random.default_rng(0).integers(0, 256, size=(120, 160, 3), dtype=np.uint8)
    frame, patches = processor.preprocess(rgb)
    assert frame.shape == (3, 56, 84) and frame.dtype == torch.float32
    assert 0.0 <= float(frame.min()) and float(frame.max()) <= 1.0
    assert patches.shape == (4 * 6, 3 * 2 * 16 * 16)
    assert float(patches.min()) >= -1.0 - 1e-6 and float(patches.max()) <= 1.0 + 1e-6
    with pytest.raises(ValueError, match=r"uint8 \[H, W, 3\]"):
        processor.preprocess(rgb.astype(np.float32))
    with pytest.raises(ValueError, match=r"uint8 \[H, W, 3\]"):
        processor.preprocess(rgb[..., :2])


@pytest.mark.parametrize("vocab", ["compact", "qwen"])
def test_processor_round_trip(tmp_path, vocab, compact, qwen):
    tokenizer = compact if vocab == "compact" else qwen
    processor = Processor(ProcessorConfig(num_history=3, actions_per_call=2, action_style="arrows"), tokenizer)
    processor.save_pretrained(tmp_path)
    loaded = Processor.from_pretrained(tmp_path)
    assert loaded.config == processor.config
    a = processor.encode_prompt("Exit the room.", 3).input_ids
    assert torch.equal(a, loaded.encode_prompt("Exit the room.", 3).input_ids)
    data = json.loads((tmp_path / "processor_config.json").read_text())
    data["num_histroy"] = 2
    (tmp_path / "processor_config.json").write_text(json.dumps(data))
    with pytest.raises(KeyError, match="num_history"):
        Processor.from_pretrained(tmp_path)


@settings(max_examples=200, deadline=None)
@given(step=st.integers(0, 600), n=st.integers(0, 12))
def test_history_sampling_is_uniform_distinct_and_causal(step, n):
    idx = sample_history(step, n)
    assert len(idx) == min(step, n)
    assert idx == sorted(set(idx)) and all(0 <= i < step for i in idx)
    if step > n >= 2:
        assert idx[0] == 0 and idx[-1] == step - 1
        gaps = np.diff(idx)
        assert gaps.max() - gaps.min() <= 1
