"""`AdaGeoVLNPolicy`: Qwen3.5 + hierarchical geometry fusion (+ a frozen GFM reference).

Training: `forward(batch) -> loss`, next-token cross-entropy on the answer (action) tokens only.
Inference: `prefill_prefix` / `decide`, the pieces the streaming `Agent` glues together.

Action decoding (scoring the action vocabulary by default): `adageovln.policy.decoding`.

The GFM is held outside the module tree: it is in no `parameters()`, `state_dict()` or optimizer,
always in eval mode, and it follows `.to()` / `.cuda()` of the policy.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from adageovln.checkpoints import untied
from adageovln.compute import DTYPE_NAMES, compute_dtype, dtype_name
from adageovln.config import preset_lookup
from adageovln.errors import CheckpointError, ConfigError
from adageovln.fusion import FusionConfig, HierarchicalFusion, InjectionPlan
from adageovln.policy.batching import make_batch, objective_units, turn_decision_positions
from adageovln.policy.config import PolicyConfig
from adageovln.policy.decoding import Decision, DecodeState, generate, score_actions
from adageovln.policy.processor import ACTION_ARROWS, ACTION_WORDS, Processor, ProcessorConfig, Prompt
from adageovln.policy.room_words import RoomWordHead, room_word_tokens
from adageovln.policy.tokenizer import QwenVocabTokenizer, TextTokenizer, build_compact_tokenizer, load_tokenizer
from adageovln.policy.vlm import (
    build_vlm,
    check_token_ids,
    decoder_layers,
    hf_config_dict,
    hidden_size,
    load_vlm,
    vlm_config,
)

MODEL_FILE = "model.safetensors"
GFM_FOLDER = "gfm"

PRESET_GFM = {"tiny": "tiny", "small": "small", "full": "vggt-1b"}
PRESET_IMAGE_SIZE = {"tiny": (64, 64), "small": (128, 128), "full": (448, 576)}
PRESET_ADAPTER_HIDDEN = {"tiny": 128, "small": 512, "full": 4096}
PRESET_COMPACT_VOCAB = {"tiny": 512, "small": 1024}
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class _FrozenReference:
    """Holds the GFM without registering it as a submodule."""

    def __init__(self, module: nn.Module | None) -> None:
        self.module = module


class AdaGeoVLNPolicy(nn.Module):
    def __init__(self, config: PolicyConfig, processor: Processor, vlm: nn.Module | None = None, gfm=None) -> None:
        super().__init__()
        self.config = config
        self.processor = processor
        dtype = _DTYPES[config.dtype]
        self.vlm = vlm if vlm is not None else build_vlm(config.vlm, dtype)
        check_token_ids(config.vlm, processor.tokenizer)
        self._check_processor(processor.config)
        fusion_config = config.fusion_config
        if fusion_config.hidden_size != hidden_size(self.vlm):
            raise ValueError(
                f"fusion hidden_size {fusion_config.hidden_size} must equal the VLM width {hidden_size(self.vlm)}"
            )
        num_layers = len(decoder_layers(self.vlm))
        if fusion_config.layers and max(fusion_config.layers) >= num_layers:
            raise ValueError(f"fusion mapping {fusion_config.sites} targets layers beyond the VLM's {num_layers}")
        self.fusion = HierarchicalFusion(fusion_config).to(dtype)
        self.subgoal_head = self._new_subgoal_head(config.subgoal_classes, config.subgoal_target, dtype) \
            if config.subgoal_classes else None
        self.match_head = nn.Linear(fusion_config.hidden_size, 2).to(dtype) if config.match_head else None
        self._gfm = _FrozenReference(None)
        if gfm is not None:
            self.attach_gfm(gfm)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_preset(
        cls,
        preset: str,
        mapping: str | tuple = "hierarchical",
        *,
        gfm=None,
        gfm_path: str | Path | None = None,
        build_gfm: bool | None = None,
        vlm_path: str | Path | None = None,
        tokenizer: TextTokenizer | None = None,
        corpus: tuple[str, ...] | list[str] = (),
        processor: dict | None = None,
        fusion: dict | None = None,
        dtype: str = "float32",
        text_layers: str = "hybrid",
    ) -> AdaGeoVLNPolicy:
        """Build a policy of a preset (`tiny`, `small`, `full`), randomly initialised unless a
        local Qwen3.5 folder `vlm_path` is given (`full`).

        GFM: `gfm` (a VGGT instance), else `gfm_path` (VGGT.from_pretrained), else a random VGGT
        of the preset when `build_gfm` (default: True for tiny/small, False for full). Small
        models include their GFM weights in the checkpoint; a `gfm_path` is referenced.
        `corpus`: texts for the compact vocabulary of tiny/small (e.g. training instructions).
        `processor` / `fusion`: overrides of the preset's ProcessorConfig / FusionConfig fields.
        `dtype`: "float32", "bfloat16", "float16" or "auto" (`adageovln.compute.compute_dtype`: bf16
        where the default device computes it natively, else float32).
        `text_layers`: the decoder's layer pattern, "hybrid" (Qwen3.5's) or a control of
        `adageovln.constants.TEXT_LAYER_PATTERNS` (e.g. "full_attention": every layer softmax
        attention); a preset built from scratch only (a `vlm_path` model keeps its own).
        """
        from adageovln.geometry import VGGTConfig

        preset_lookup(PRESET_GFM, preset, "policy preset")
        if vlm_path is not None and text_layers != "hybrid":
            raise ValueError(f"text_layers={text_layers!r} builds a VLM from scratch, but a loaded vlm_path keeps "
                             "its own layers: leave text_layers at 'hybrid'")
        if dtype == "auto":
            dtype = DTYPE_NAMES[dtype_name(compute_dtype())]
        torch_dtype = _DTYPES[dtype]
        processor_fields = {"image_size": PRESET_IMAGE_SIZE[preset], **(processor or {})}
        processor_config = ProcessorConfig(**processor_fields)
        if tokenizer is None:
            if preset == "full":
                tokenizer = load_tokenizer(vlm_path) if vlm_path is not None else QwenVocabTokenizer()
            else:
                corpus = [*corpus, processor_config.task_template, *processor_config.action_help.values(),
                          processor_config.room_template.replace("{room}", " "), *processor_config.room_names]
                tokenizer = build_compact_tokenizer(
                    corpus, PRESET_COMPACT_VOCAB[preset], reserved=(*ACTION_WORDS, *ACTION_ARROWS)
                )
        if vlm_path is not None:
            vlm = load_vlm(vlm_path, torch_dtype)
            vlm_dict = hf_config_dict(vlm)
            preset_name = "custom"
        else:
            vlm_dict = vlm_config(preset, tokenizer, text_layers)
            vlm = build_vlm(vlm_dict, torch_dtype)
            preset_name = preset
        if build_gfm is None:
            build_gfm = preset != "full"
        if gfm is None and gfm_path is not None:
            from adageovln.geometry import VGGT

            gfm = VGGT.from_pretrained(str(gfm_path))
        if gfm is None and build_gfm:
            from adageovln.geometry import VGGT

            gfm = VGGT(VGGTConfig.preset(PRESET_GFM[preset]))
        feature_dim = gfm.config.feature_dim if gfm is not None else VGGTConfig.preset(PRESET_GFM[preset]).feature_dim
        fusion_config = FusionConfig(
            feature_dim=feature_dim,
            hidden_size=int(vlm_dict["text_config"]["hidden_size"]),
            mapping=mapping,
            adapter_hidden=PRESET_ADAPTER_HIDDEN[preset],
            **(fusion or {}),
        )
        config = PolicyConfig(
            vlm_preset=preset_name,
            vlm=vlm_dict,
            fusion=fusion_config.to_dict(),
            gfm_preset=PRESET_GFM[preset] if gfm is not None and gfm_path is None else None,
            gfm_path=str(gfm_path) if gfm_path is not None else None,
            gfm_included=gfm is not None and gfm_path is None and preset != "full",
            dtype=dtype,
        )
        return cls(config, Processor(processor_config, tokenizer), vlm=vlm, gfm=gfm)

    def _check_processor(self, pc: ProcessorConfig) -> None:
        vision = self.config.vlm["vision_config"]
        for ours, theirs, default in (
            ("vlm_patch_size", "patch_size", 16),
            ("merge_size", "spatial_merge_size", 2),
            ("temporal_patch_size", "temporal_patch_size", 2),
        ):
            value = vision.get(theirs, default)
            if getattr(pc, ours) != value:
                raise ValueError(f"processor {ours}={getattr(pc, ours)} but the VLM vision tower has {theirs}={value}")

    def add_subgoal_head(self, classes: int, target: str = "rooms", words: list[list[str]] | None = None,
                         replace: bool = False) -> None:
        """Give this policy a freshly initialised sub-goal head of `classes` outputs predicting
        `target` (see `PolicyConfig.subgoal_classes` / `subgoal_target`; "room_words" needs `words`,
        the names of each class's room); a policy that already has one of that size and target keeps it.
        A head of another size or target is an error, unless `replace` (a heads-only run, where the
        head is all that trains): then the new head takes its place."""
        have = (self.config.subgoal_classes, self.config.subgoal_target)
        if self.subgoal_head is not None and have != (classes, target) and replace:
            self.subgoal_head = None
        if self.subgoal_head is not None:
            if have != (classes, target):
                raise ValueError(f"this policy's sub-goal head predicts {have[1]!r} with {have[0]} classes, "
                                 f"not {target!r} with {classes}")
            return
        self.config = dataclasses.replace(self.config, subgoal_classes=classes, subgoal_target=target,
                                          subgoal_words=[list(w) for w in words or []])
        self.subgoal_head = self._new_subgoal_head(classes, target, self.dtype).to(self.device)

    def _new_subgoal_head(self, classes: int, target: str, dtype: torch.dtype) -> nn.Module:
        """A linear head of `classes` outputs, or for "room_words" the language-model head's room-name
        logits (`adageovln.policy.room_words`; no parameters of its own)."""
        if target != "room_words":
            return nn.Linear(self.config.fusion_config.hidden_size, classes).to(dtype)
        words = self.config.subgoal_words
        if classes != len(words):
            raise ValueError(f"the room_words head needs the names of each of its {classes} rooms (subgoal_words), "
                             f"got {len(words)}")
        groups = room_word_tokens(self.processor.tokenizer, words)
        return RoomWordHead(lambda: self.vlm.lm_head, groups)

    def add_match_head(self) -> None:
        """Give this policy a freshly initialised instruction-match head (`PolicyConfig.match_head`);
        a policy that has one keeps it."""
        if self.match_head is None:
            self.config = dataclasses.replace(self.config, match_head=True)
            self.match_head = nn.Linear(self.config.fusion_config.hidden_size, 2).to(self.device, self.dtype)

    def use_window_turns(self, turns: int) -> None:
        """Run this dialogue policy with windows of `turns` turns (an inference-time change: the
        Agent re-prefills instruction + memory frames every `turns` steps; training samples and a
        saved checkpoint take it too). A ConfigError for `turns` < 1 or a per-step policy."""
        pc = self.processor.config
        if turns < 1:
            raise ConfigError(f"window_turns must be >= 1 turn per dialogue window, got {turns}")
        if pc.prompt_mode != "dialogue":
            raise ConfigError(f"window_turns changes dialogue windows, but this policy uses prompt_mode {pc.prompt_mode!r}: "
                              "leave the window length unset for it")
        self.processor.config = dataclasses.replace(pc, window_turns=turns)

    def attach_gfm(self, gfm) -> None:
        """Use `gfm` (frozen, eval) as the policy's geometry model."""
        fusion = self.config.fusion_config
        if gfm.config.feature_dim != fusion.feature_dim:
            raise ValueError(
                f"GFM feature_dim {gfm.config.feature_dim} does not match the fusion's {fusion.feature_dim}"
            )
        if gfm.config.patch_size != self.processor.config.gfm_patch_size:
            raise ValueError(
                f"GFM patch size {gfm.config.patch_size} but the processor aligns grids for "
                f"{self.processor.config.gfm_patch_size}"
            )
        gfm.requires_grad_(False)
        gfm.eval()
        self._gfm.module = gfm

    @property
    def gfm(self):
        return self._gfm.module

    def _apply(self, fn, recurse=True):
        super()._apply(fn, recurse)
        if self._gfm.module is not None:
            self._gfm.module._apply(fn, recurse)
        return self

    def train(self, mode: bool = True):
        super().train(mode)
        if self._gfm.module is not None:
            self._gfm.module.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        """VLM and fusion parameters (the GFM is never among them)."""
        return [p for p in self.parameters() if p.requires_grad]

    @property
    def device(self) -> torch.device:
        return self.vlm.get_input_embeddings().weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.vlm.get_input_embeddings().weight.dtype

    # ------------------------------------------------------------------ building blocks
    def embed_tokens(self, input_ids: torch.Tensor) -> torch.Tensor:
        """VLM input embeddings `[..., D]` of token ids."""
        return self.vlm.get_input_embeddings()(input_ids.to(self.device))

    def encode_images(self, pixel_values: torch.Tensor, num_images: int) -> torch.Tensor:
        """`pixel_values: [num_images * grid_h * grid_w, 3·T·p·p]` → merged image embeddings
        `[num_images * tokens_per_image, D]`, image after image."""
        grid = self.processor.image_grid_thw(num_images).to(self.device)
        out = self.vlm.model.get_image_features(pixel_values.to(self.device, self.dtype), grid)
        return torch.cat(out.pooler_output, dim=0)

    def fusion_deltas(
        self, geometry: dict[int, torch.Tensor], projections: dict[str, torch.Tensor] | None = None
    ) -> dict[int, torch.Tensor]:
        """`geometry[depth]: [F, grid_h * grid_w, 2C]` for F frames → Δ per decoder layer `[F · n, D]`.
        `projections`: Φ outputs already computed for these frames, by fusion site (`HierarchicalFusion.deltas`)."""
        gh, gw = self.processor.config.vlm_grid
        needed = {d: geometry[d].to(self.device, self.dtype) for d in self.fusion.config.depths if d in geometry}
        for depth, tokens in needed.items():
            if tokens.dim() != 3 or tokens.shape[1] != gh * gw:
                raise ValueError(
                    f"GFM features of depth {depth} have shape {tuple(tokens.shape)}; expected "
                    f"[frames, {gh * gw}, {self.fusion.config.feature_dim}] for the {gh}x{gw} patch grid of "
                    f"VLM images {self.processor.config.image_size} (GFM input {self.processor.config.gfm_image_size})"
                )
        return self.fusion.deltas(needed, gh, gw, projections)

    @torch.no_grad()
    def geometry_features(self, frames: torch.Tensor) -> dict[int, torch.Tensor]:
        """GFM features of one sample's frames for training: `frames: float [S, 3, Hg, Wg] in [0, 1]`
        (oldest first) streamed causally through the frozen GFM with full retention, as at
        inference → `{depth: [S, grid_h · grid_w, 2C]}` for the fusion depths."""
        from adageovln.geometry import GeometryStream

        if self.gfm is None:
            raise ValueError("geometry_features needs a policy with a GFM")
        depths = self.fusion.config.depths
        if not depths:
            return {}
        stream = GeometryStream(self.gfm, depths=depths, heads=())
        steps = stream.run(frames.to(self.device))
        return {d: torch.stack([s.features[d] for s in steps]) for d in depths}

    def position_ids(self, input_ids: torch.Tensor, attention_mask: torch.Tensor | None = None) -> torch.Tensor:
        """`[4, B, T]`: the text position, then Qwen3.5's 3D M-RoPE positions (`get_rope_index`)
        over the whole sequence, so that chunks fed on top of a cache can be sliced from it."""
        input_ids = input_ids.to(self.device)
        image_mask = input_ids == self.processor.image_token_id
        num_images = int(image_mask.sum()) // self.processor.config.tokens_per_image
        grid = self.processor.image_grid_thw(num_images).to(self.device) if num_images else None
        mask = attention_mask.to(self.device) if attention_mask is not None else None
        rope, _ = self.vlm.model.get_rope_index(input_ids, image_mask.int(), image_grid_thw=grid, attention_mask=mask)
        if mask is None:
            text = torch.arange(input_ids.shape[1], device=self.device).expand(input_ids.shape[0], -1)
        else:
            text = (mask.long().cumsum(-1) - 1).clamp_min(0)
        return torch.cat([text[None], rope], dim=0)

    def language_model(
        self,
        inputs_embeds: torch.Tensor,
        position_ids: torch.Tensor,
        *,
        attention_mask: torch.Tensor | None = None,
        cache=None,
        plan: InjectionPlan | None = None,
        logits_to_keep: int = 0,
    ):
        """One decoder pass with the fusion plan injected; returns the transformers output."""
        with self.fusion.inject(decoder_layers(self.vlm), plan):
            return self.vlm(
                inputs_embeds=inputs_embeds,
                position_ids=position_ids,
                attention_mask=attention_mask,
                cache=cache,
                use_cache=cache is not None,
                logits_to_keep=logits_to_keep,
            )

    def new_cache(self):
        from transformers import DynamicCache

        return DynamicCache(config=self.vlm.config)

    # ------------------------------------------------------------------ training
    def make_batch(self, examples: list[dict], room_weight: float = 1.0) -> dict:
        """Collate training examples for `forward` (`adageovln.policy.batching.make_batch`)."""
        return make_batch(self.processor, examples, room_weight)

    def forward(self, batch: dict) -> torch.Tensor:
        """The training objective of `batch` (see `make_batch`), a weighted mean over its units:

            (Σ w·CE_answer + s·CE_subgoal·Σ w + m·Σ CE_match) / (Σ w + m·n_match)

        - answer tokens count with their `label_weights` w (1 when absent);
        - `subgoal_weight` s (a batch entry, 0 when absent) times the sub-goal head's mean
          cross-entropy at each turn's decision position where `subgoal_targets` give one;
        - `match_weight` m (a batch entry, 0 when absent) times the instruction-match head's
          cross-entropy at each of the n_match turns that `match_targets` score (own 1 / other 0).

        Without match turns this is the answer tokens' weighted mean plus s times the sub-goal mean.
        `objective_units` gives the denominator, so that a caller can sum over batches."""
        input_ids = batch["input_ids"].to(self.device)
        attention = batch["attention_mask"].to(self.device)
        labels = batch["labels"].to(self.device)
        image_mask = input_ids == self.processor.image_token_id
        embeds = self.embed_tokens(input_ids)
        images = self.encode_images(batch["pixel_values"], batch["num_images"])
        if images.shape[0] != int(image_mask.sum()):
            raise ValueError(f"batch has {int(image_mask.sum())} image tokens but {images.shape[0]} image embeddings")
        embeds = embeds.masked_scatter(image_mask[..., None], images.to(embeds.dtype))
        plan = InjectionPlan.from_mask(image_mask, self.fusion_deltas(batch["geometry"]))
        if self.match_head is None and "match_targets" in batch and float(batch.get("match_weight", 0.0)) > 0:
            raise ValueError("batch has match_targets but this policy has no instruction-match head (add_match_head)")
        heads = [(name, head, batch[f"{name}_targets"]) for name, head in
                 (("subgoal", self.subgoal_head), ("match", self.match_head))
                 if head is not None and f"{name}_targets" in batch]
        with self._lm_head_inputs(bool(heads)) as captured:
            out = self.language_model(embeds, self.position_ids(input_ids, attention), attention_mask=attention,
                                      plan=plan)
        logits = out.logits[:, :-1].float()
        targets = labels[:, 1:]
        token_loss = F.cross_entropy(logits.transpose(1, 2), targets, ignore_index=-100, reduction="none")
        weights = batch.get("label_weights")
        token_weights = (targets != -100).to(token_loss)
        if weights is not None:
            token_weights = token_weights * weights[:, 1:].to(token_loss)
        answer_weight = token_weights.sum()
        total = (token_loss * token_weights).sum()
        if heads:
            rows, cols = turn_decision_positions(batch["answer_turns"].to(self.device))
            states = captured[0][rows, cols]
        for name, head, head_targets in heads:
            head_logits = head(states).float()
            head_targets = head_targets.to(self.device)
            if head_logits.shape[0] != head_targets.shape[0]:
                raise ValueError(f"batch has {head_logits.shape[0]} turns but {head_targets.shape[0]} {name}_targets")
            weight = float(batch.get(f"{name}_weight", 0.0))
            scored = head_targets >= 0
            if weight == 0 or not bool(scored.any()):
                total = total + 0.0 * head_logits.sum()  # the head takes part (DDP) without a gradient
            elif name == "subgoal":
                total = total + weight * F.cross_entropy(head_logits, head_targets, ignore_index=-100) * answer_weight
            else:
                total = total + weight * F.cross_entropy(head_logits[scored], head_targets[scored], reduction="sum")
        return total / objective_units(batch).to(total).clamp_min(1e-12)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def prefill_prefix(self, prompt: Prompt):
        """KV/recurrent cache of the prompt's frame-independent prefix (constant per episode)."""
        ids = prompt.input_ids[None, : prompt.prefix_len].to(self.device)
        cache = self.new_cache()
        positions = torch.arange(prompt.prefix_len, device=self.device).view(1, 1, -1).expand(4, 1, -1)
        self.language_model(self.embed_tokens(ids), positions, cache=cache, logits_to_keep=1)
        return cache

    @torch.no_grad()
    def decide(
        self,
        prompt: Prompt,
        image_embeds: torch.Tensor,
        deltas: dict[int, torch.Tensor],
        prefix_cache=None,
        decoding: str = "scores",
        ruled_out: tuple[int, ...] = (),
    ) -> Decision:
        """Actions for one prompt.

        `image_embeds: [num_images · tokens_per_image, D]` and `deltas[layer]` (same rows) for the
        prompt's images in order. With `prefix_cache` (from `prefill_prefix`, not modified) only
        the tokens after the prefix are run, at positions sliced from the whole-sequence M-RoPE.
        `decoding`: "scores" (action-vocabulary scoring, see module doc) or "generate".
        `ruled_out`: action ids the first answer position may not choose (STOP: no position),
        "scores" decoding only (`decoding.score_actions`); `first_logits` still scores them all.
        """
        ids = prompt.input_ids[None].to(self.device)
        start = prompt.prefix_len if prefix_cache is not None else 0
        cache = copy.deepcopy(prefix_cache) if prefix_cache is not None else self.new_cache()
        decision, _ = self.decide_turn(cache, ids, start, image_embeds, deltas, decoding, ruled_out)
        return decision

    @contextlib.contextmanager
    def _lm_head_inputs(self, enabled: bool):
        """A list that receives the language-model head's input (the decoder's last hidden states)
        of every call inside the block while `enabled`; the heads read their states from it."""
        captured: list[torch.Tensor] = []
        hook = self.vlm.lm_head.register_forward_pre_hook(lambda _, args: captured.append(args[0])) if enabled else None
        try:
            yield captured
        finally:
            if hook is not None:
                hook.remove()

    @torch.no_grad()
    def decide_turn(
        self,
        cache,
        ids: torch.Tensor,
        start: int,
        image_embeds: torch.Tensor,
        deltas: dict[int, torch.Tensor],
        decoding: str = "scores",
        ruled_out: tuple[int, ...] = (),
    ) -> tuple[Decision, int]:
        """Run `ids[:, start:]` on top of `cache` (which holds `ids[:, :start]`; modified in place)
        and choose the actions at its end.

        `ids: int64 [1, T]` is the whole sequence so far (its M-RoPE positions are computed over
        all of it and sliced); `image_embeds` / `deltas[layer]` cover the image tokens of the new
        chunk only. Returns the decision and how many of its answer tokens the cache now holds
        (decoding feeds chosen tokens while candidates share a prefix): the caller feeds the rest.
        A policy with a sub-goal head also reads it at the first answer position, the turn's
        decision state (`Decision.subgoal_probs`).
        """
        with self._lm_head_inputs(self.subgoal_head is not None) as captured:
            logits, positions = self.feed(cache, ids, start, image_embeds, deltas)
        state = DecodeState(self, cache, text_pos=ids.shape[1], rope_pos=int(positions[1:].max()) + 1)
        if decoding == "scores":
            decision = score_actions(self.processor, logits, state, tuple(ruled_out))
        elif decoding == "generate":
            if ruled_out:
                raise ValueError(f"ruled_out={tuple(ruled_out)} needs decoding='scores': free generation cannot rule "
                                 "actions out")
            decision = generate(self.processor, logits, state)
        else:
            raise ValueError(f"decoding must be 'scores' or 'generate', got {decoding!r}")
        if captured:  # the hidden state the first answer logits were read from
            decision.subgoal_probs = torch.softmax(self.subgoal_head(captured[0][0, -1:]).float()[0], dim=0).cpu()
        return decision, state.text_pos - ids.shape[1]

    @torch.no_grad()
    def feed(self, cache, ids: torch.Tensor, start: int, image_embeds: torch.Tensor | None = None,
             deltas: dict[int, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Append `ids[:, start:]` (`int64 [1, T]`, the whole sequence so far) to `cache`, with
        the images of that chunk (`image_embeds [n, D]`, fusion `deltas`) when it has any.
        Returns the logits `[V]` at the chunk's last token and the sequence's positions `[4, 1, T]`."""
        positions = self.position_ids(ids)
        chunk = ids[:, start:]
        mask = chunk == self.processor.image_token_id
        embeds = self.embed_tokens(chunk)
        plan = None
        if bool(mask.any()):
            embeds = embeds.masked_scatter(mask[..., None], image_embeds.to(self.dtype))
            plan = InjectionPlan.from_mask(mask, deltas or {})
        out = self.language_model(embeds, positions[:, :, start:], cache=cache, plan=plan, logits_to_keep=1)
        return out.logits[0, -1], positions

    # ------------------------------------------------------------------ io
    def save_pretrained(self, folder: str | Path, state_dict: dict[str, torch.Tensor] | None = None) -> None:
        """`config.json` + `model.safetensors` (VLM + fusion) + processor files (+ `gfm/`): the one
        checkpoint layout. `state_dict`: the weights to write instead of this module's own (FSDP's
        gathered full state; tied entries are written once)."""
        from safetensors.torch import save_file, save_model

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        self.config.save(folder)
        if state_dict is None:
            save_model(self, str(folder / MODEL_FILE))
        else:
            save_file({k: v.contiguous() for k, v in untied(state_dict).items()}, str(folder / MODEL_FILE))
        self.processor.save_pretrained(folder)
        if self.config.gfm_included:
            if self.gfm is None:
                raise ValueError("config says the GFM is included but the policy holds none")
            self.gfm.save_pretrained(folder / GFM_FOLDER)

    @classmethod
    def from_pretrained(cls, folder: str | Path, gfm=None) -> AdaGeoVLNPolicy:
        """Load a checkpoint written by `save_pretrained` (strict config and weights)."""
        from safetensors.torch import load_model

        from adageovln.checkpoints import check_safetensors

        folder = Path(folder)
        config = PolicyConfig.load(folder)
        processor = Processor.from_pretrained(folder)
        check_safetensors(folder / MODEL_FILE)
        if gfm is None:
            gfm = _load_gfm(folder, config)
        policy = cls(config, processor, gfm=gfm)
        try:
            load_model(policy, str(folder / MODEL_FILE), strict=True)
        except RuntimeError as exc:
            raise CheckpointError(f"{folder / MODEL_FILE} does not match config.json: {exc}") from exc
        return policy


def _load_gfm(folder: Path, config: PolicyConfig):
    from adageovln.geometry import VGGT

    if config.gfm_included:
        return VGGT.from_pretrained(folder / GFM_FOLDER)
    if config.gfm_path is not None:
        return VGGT.from_pretrained(config.gfm_path)
    return None
