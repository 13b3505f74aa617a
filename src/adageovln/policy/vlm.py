"""The VLM: Qwen3.5 (`transformers.Qwen3_5ForConditionalGeneration`), built from a config in code
or loaded from a local Hugging Face folder. Nothing is downloaded.

Presets (the token ids of `tiny`/`small` come from the compact tokenizer and are filled in by
`vlm_config`; `full` uses the Qwen3.5 vocabulary ids):

| preset | text: hidden × layers (linear/full) | vision: hidden × depth | vocab |
|---|---|---|---|
| `tiny` | 64 × 4 (3/1) | 32 × 1 | compact (~600) |
| `small` | 256 × 4 (3/1) | 96 × 2 | compact (~1.1k) |
| `full` | 2560 × 32 (24/8), Qwen3.5-4B | 1024 × 24 | 248,320 |

`vlm_config(..., text_layers=NAME)` replaces Qwen3.5's layer pattern by another of
`TEXT_LAYER_PATTERNS`: "full_attention" makes every decoder layer softmax attention (e.g. `small`:
256 × 4 (0/4)), the all-softmax control of issue 17; "linear_first" (linear, full, full, full) and
"alternating" (linear, full) keep one Gated-DeltaNet layer under more attention layers.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import torch

from adageovln.config import preset_lookup
from adageovln.constants import TEXT_LAYER_PATTERNS
from adageovln.policy.tokenizer import IMAGE_PAD, VIDEO_PAD, VISION_END, VISION_START, TextTokenizer

_QWEN35_4B_TEXT = {
    "vocab_size": 248320,
    "hidden_size": 2560,
    "intermediate_size": 9216,
    "num_hidden_layers": 32,
    "num_attention_heads": 16,
    "num_key_value_heads": 4,
    "head_dim": 256,
    "linear_conv_kernel_dim": 4,
    "linear_key_head_dim": 128,
    "linear_value_head_dim": 128,
    "linear_num_key_heads": 16,
    "linear_num_value_heads": 32,
    "max_position_embeddings": 262144,
    "rms_norm_eps": 1e-6,
    "tie_word_embeddings": True,
    "eos_token_id": 248044,
    "rope_parameters": {
        "rope_type": "default",
        "rope_theta": 10000000.0,
        "partial_rotary_factor": 0.25,
        "mrope_section": [11, 11, 10],
        "mrope_interleaved": True,
    },
}
_QWEN35_4B_VISION = {
    "depth": 24,
    "hidden_size": 1024,
    "intermediate_size": 4096,
    "num_heads": 16,
    "out_hidden_size": 2560,
    "patch_size": 16,
    "spatial_merge_size": 2,
    "temporal_patch_size": 2,
    "num_position_embeddings": 2304,
}

VLM_PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "text_config": {
            "vocab_size": 0,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 4,
            "num_attention_heads": 2,
            "num_key_value_heads": 1,
            "head_dim": 32,
            "linear_num_key_heads": 2,
            "linear_num_value_heads": 2,
            "linear_key_head_dim": 16,
            "linear_value_head_dim": 16,
            "max_position_embeddings": 4096,
            "tie_word_embeddings": True,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 10000.0,
                "partial_rotary_factor": 0.25,
                "mrope_section": [2, 1, 1],
                "mrope_interleaved": True,
            },
        },
        "vision_config": {
            "depth": 1,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "out_hidden_size": 64,
            "patch_size": 16,
            "num_position_embeddings": 64,
        },
        "tie_word_embeddings": True,
    },
    "small": {
        "text_config": {
            "vocab_size": 0,
            "hidden_size": 256,
            "intermediate_size": 768,
            "num_hidden_layers": 4,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 64,
            "linear_num_key_heads": 4,
            "linear_num_value_heads": 4,
            "linear_key_head_dim": 32,
            "linear_value_head_dim": 32,
            "max_position_embeddings": 16384,
            "tie_word_embeddings": True,
            # 1/sqrt(hidden) instead of Qwen's 0.02 (tuned for width 2560): at 0.02 a width-256 model
            # trained from scratch starts with its answer position nearly blind to the image tokens
            # (changing the frames moves its layer-2 state by ~2e-3 of its size, ~5e-2 at 0.0625:
            # benchmarks/bench_image_sensitivity.py)
            # and SFT stalls at the majority action
            "initializer_range": 0.0625,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 100000.0,
                "partial_rotary_factor": 0.25,
                "mrope_section": [4, 2, 2],
                "mrope_interleaved": True,
            },
        },
        "vision_config": {
            "depth": 2,
            "hidden_size": 96,
            "intermediate_size": 192,
            "num_heads": 2,
            "out_hidden_size": 256,
            "patch_size": 16,
            "num_position_embeddings": 256,
        },
        "tie_word_embeddings": True,
    },
    "full": {
        "text_config": _QWEN35_4B_TEXT,
        "vision_config": _QWEN35_4B_VISION,
        "image_token_id": 248056,
        "video_token_id": 248057,
        "vision_start_token_id": 248053,
        "vision_end_token_id": 248054,
        "tie_word_embeddings": True,
    },
}


def text_layer_types(text_layers: str, num_layers: int) -> list[str] | None:
    """The `layer_types` list of pattern `text_layers` over `num_layers` decoder layers (None for
    "hybrid": Qwen3.5's default, left to the config)."""
    if text_layers not in TEXT_LAYER_PATTERNS:
        raise ValueError(f"text_layers must be one of {tuple(TEXT_LAYER_PATTERNS)}, got {text_layers!r}")
    unit = TEXT_LAYER_PATTERNS[text_layers]
    return None if unit is None else [unit[i % len(unit)] for i in range(num_layers)]


def vlm_config(preset: str, tokenizer: TextTokenizer | None = None, text_layers: str = "hybrid") -> dict[str, Any]:
    """The `Qwen3_5Config` dictionary of a preset.

    For `tiny`/`small` the vocabulary size and the vision token ids come from `tokenizer` (the
    compact vocabulary); for `full` they are Qwen3.5's own and the tokenizer must agree.
    `text_layers`: a `TEXT_LAYER_PATTERNS` name; any but "hybrid" writes `layer_types`
    (`text_layer_types`; with "full_attention" the Gated-DeltaNet weights are not built at all).
    """
    config = copy.deepcopy(preset_lookup(VLM_PRESETS, preset, "VLM preset"))
    text = config["text_config"]
    layer_types = text_layer_types(text_layers, int(text["num_hidden_layers"]))
    if layer_types is not None:
        text["layer_types"] = layer_types
    if preset != "full":
        if tokenizer is None:
            raise ValueError(f"VLM preset {preset!r} needs its compact tokenizer for the vocabulary size and token ids")
        config["text_config"]["vocab_size"] = tokenizer.vocab_size
        config["image_token_id"] = tokenizer.token_id(IMAGE_PAD)
        config["video_token_id"] = tokenizer.token_id(VIDEO_PAD)
        config["vision_start_token_id"] = tokenizer.token_id(VISION_START)
        config["vision_end_token_id"] = tokenizer.token_id(VISION_END)
    if tokenizer is not None:
        check_token_ids(config, tokenizer)
    return config


def mrope_axis_frequencies(text_config: dict[str, Any]) -> dict[str, list[float]]:
    """Rotation per position step (radians) of each rotary pair, by the M-RoPE axis it serves.

    Qwen3.5 rotates `head_dim · partial_rotary_factor` dimensions, i.e. that many / 2 pairs with
    inverse frequencies `theta^(-2i / dim)`, and assigns them interleaved: pairs 1, 4, 7, … (first
    `mrope_section[1]` of them) follow the image row (H), pairs 2, 5, 8, … (first `mrope_section[2]`)
    the image column (W), all others the temporal / text position (T). Within one image, neighbouring
    merged tokens differ by 1 in H or W, so `max(result["w"])` is the largest rotation an attention
    score can see between horizontally adjacent image tokens (Qwen3.5-4B: 0.365).
    Returns `{"t": [...], "h": [...], "w": [...]}`, each sorted high to low.
    """
    rope = text_config["rope_parameters"]
    dim = int(text_config["head_dim"] * rope.get("partial_rotary_factor", 1.0))
    pairs = dim // 2
    inverse = [rope["rope_theta"] ** (-2 * i / dim) for i in range(pairs)]
    section = rope.get("mrope_section", [11, 11, 10])
    if sum(section) != pairs:
        raise ValueError(f"mrope_section {section} must sum to the {pairs} rotary pairs (head_dim × partial_rotary_factor / 2)")
    axis = ["t"] * pairs
    for name, offset, count in (("h", 1, section[1]), ("w", 2, section[2])):
        for i in range(offset, min(3 * count, pairs), 3):
            axis[i] = name
    return {name: sorted((f for f, a in zip(inverse, axis) if a == name), reverse=True) for name in ("t", "h", "w")}


def check_token_ids(config: dict[str, Any], tokenizer: TextTokenizer) -> None:
    """The VLM's vision token ids must be the tokenizer's; vocabulary must fit the embedding."""
    for key, token in (
        ("image_token_id", IMAGE_PAD),
        ("vision_start_token_id", VISION_START),
        ("vision_end_token_id", VISION_END),
    ):
        if key in config and config[key] != tokenizer.token_id(token):
            raise ValueError(
                f"VLM config {key}={config[key]} but the tokenizer maps {token} to {tokenizer.token_id(token)}"
            )
    if tokenizer.vocab_size > config["text_config"]["vocab_size"]:
        raise ValueError(
            f"tokenizer has {tokenizer.vocab_size} tokens but the VLM embeds {config['text_config']['vocab_size']}"
        )


def build_vlm(config: dict[str, Any], dtype: torch.dtype = torch.float32):
    """A randomly initialised `Qwen3_5ForConditionalGeneration` from a config dictionary.

    Parameters are allocated directly in `dtype` and initialised once by transformers' own
    `initialize_weights` (torch's per-layer default init is skipped: it would be overwritten).
    """
    from transformers import Qwen3_5Config, Qwen3_5ForConditionalGeneration
    from transformers.initialization import no_init_weights

    hf_config = Qwen3_5Config(**copy.deepcopy(config))
    hf_config.text_config._attn_implementation = "sdpa"
    hf_config.vision_config._attn_implementation = "sdpa"
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with no_init_weights():
            model = Qwen3_5ForConditionalGeneration(hf_config)
    finally:
        torch.set_default_dtype(previous)
    model.initialize_weights()
    init_linear_attention(model)
    model.tie_weights()
    return model


# Mamba-2's time-step range: a token's keep factor exp(-A·dt) per head then lies in
# [exp(-16·0.1), exp(-1·1e-3)] = [0.20, 0.999], so the recurrent state carries the image and
# instruction tokens to the answer position. transformers' from-scratch default (dt_bias = 1,
# A ~ U(0.01, 16)) keeps exp(-1.31·A) per token: ≤ 1e-9 over a 16-token image in most heads.
LINEAR_ATTENTION_DT_RANGE = (1e-3, 1e-1)
LINEAR_ATTENTION_A_RANGE = (1.0, 16.0)


def init_linear_attention(model, dt_range: tuple[float, float] = LINEAR_ATTENTION_DT_RANGE,
                          a_range: tuple[float, float] = LINEAR_ATTENTION_A_RANGE) -> int:
    """Re-initialise every Gated-DeltaNet layer's decay as Mamba-2 does; returns how many.

    Per value head: dt ~ log-uniform(`dt_range`), `dt_bias = softplus⁻¹(dt) = dt + log(1 − e^(−dt))`
    (so the time step is dt where the input projection `a` is 0), and `A_log = log(A)` with
    A ~ U(`a_range`). The layer decays its state by exp(−A · softplus(a + dt_bias)) per token.
    Only for models built from scratch: a loaded checkpoint keeps its trained values.
    """
    low, high = dt_range
    if not 0 < low <= high or not 0 < a_range[0] <= a_range[1]:
        raise ValueError(f"init_linear_attention: need 0 < dt {dt_range} and 0 < A {a_range}, low <= high")
    count = 0
    for module in model.modules():
        if not (hasattr(module, "dt_bias") and hasattr(module, "A_log")):
            continue
        heads = module.dt_bias.shape[0]
        with torch.no_grad():
            u = torch.rand(heads, dtype=torch.float64)
            dt = torch.exp(u * (math.log(high) - math.log(low)) + math.log(low))
            module.dt_bias.copy_(dt + torch.log(-torch.expm1(-dt)))
            a = torch.empty(heads, dtype=torch.float64).uniform_(*a_range)
            module.A_log.copy_(a.log())
        count += 1
    return count


def load_vlm(folder: str | Path, dtype: torch.dtype | None = None):
    """A Qwen3.5 checkpoint from a local Hugging Face folder (config.json + safetensors), offline,
    in `dtype` (default: `adageovln.compute.compute_dtype()`, bf16 only where it runs natively)."""
    from transformers import Qwen3_5ForConditionalGeneration

    folder = Path(folder)
    if not (folder / "config.json").is_file():
        raise FileNotFoundError(f"{folder} is not a Hugging Face model folder (no config.json); give a local Qwen3.5 folder")
    if dtype is None:
        from adageovln.compute import compute_dtype

        dtype = compute_dtype()
    return Qwen3_5ForConditionalGeneration.from_pretrained(str(folder), dtype=dtype, local_files_only=True)


def hf_config_dict(model) -> dict[str, Any]:
    """The constructor dictionary of a loaded model's `Qwen3_5Config` (to rebuild it exactly)."""
    data = model.config.to_dict()
    keep = {"text_config", "vision_config", "image_token_id", "video_token_id", "vision_start_token_id",
            "vision_end_token_id", "tie_word_embeddings"}
    return {k: v for k, v in data.items() if k in keep}


def decoder_layers(model) -> torch.nn.ModuleList:
    return model.model.language_model.layers


def hidden_size(model) -> int:
    return int(model.config.text_config.hidden_size)
