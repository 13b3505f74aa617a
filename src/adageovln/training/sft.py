"""Policy SFT: teacher forcing on the action tokens with the GFM frozen.

What trains: every VLM parameter (optionally not the vision tower, `freeze_vision`, as JanusVLN)
and every fusion parameter. The GFM is held outside the policy's module tree: it is in no
optimizer group, never in train mode, and its features come from a `FeatureCache` (or are
streamed on the fly). Loss units are answer tokens: the loss of a step is the mean token
cross-entropy over its global batch, whatever the process count and accumulation.

Logged per step: loss, per-action accuracy of the first answer token (argmax over the four
actions' first tokens, for the samples whose first target is that action) and overall accuracy.

Presets: `small` (the shipped recipe), `tiny` (tests), `full` (Qwen3.5-4B + VGGT-1B on GPUs: the
paper's R2R + RxR setting; see `adageovln.training.distributed` for the 8-GPU FSDP launch).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from adageovln.config import preset_lookup
from adageovln.constants import ACTION_NAMES, ROOM_HINT_FIELDS, SUBGOAL_FIELDS
from adageovln.data.trajectories import Trajectories
from adageovln.envs.world.house import ROOM_TYPES
from adageovln.envs.world.instructions import ROOM_NAMES
from adageovln.envs.world.subgoals import near_goal_bins, near_goal_probability, subgoal_classes
from adageovln.errors import ConfigError
from adageovln.evaluation.stop_signal import rank_auc
from adageovln.policy.batching import example_turns, objective_units, turn_decision_positions
from adageovln.training.distributed import DistContext
from adageovln.training.feature_cache import FeatureCache
from adageovln.training.instruction_match import (
    MatchPlan,
    match_hits,
    match_negatives,
    match_targets,
    with_other_instruction,
)
from adageovln.training.loop import LoopConfig, OptimConfig, config_dict, finished_before, save_recipe, train
from adageovln.training.step_samples import ConcatSamples, StepSamples, subgoal_target_of


@dataclass
class SFTConfig:
    """What to fine-tune and on what.

    - `policy_preset` / `mapping` / `text_layers`: `AdaGeoVLNPolicy.from_preset` arguments (the
      last: "hybrid", Qwen3.5's pattern, or a control of `constants.TEXT_LAYER_PATTERNS` such as
      "full_attention", every decoder layer softmax attention; unused with `init`); `processor` and
      `fusion`: overrides of the preset's fields; `vlm_path`: a local Qwen3.5 folder (`full`).
    - `gfm`: the frozen GFM folder (None: the preset's random GFM; tests only).
    - `init`: start from a policy checkpoint folder instead (its architecture and processor win);
      `init_processor`: processor fields replaced on that policy, for a prompt format the weights
      can be fine-tuned into (e.g. `{"answer_history": "hidden"}`); unused without `init`.
    - `data`: trajectory root (annotations.json), or a list of roots trained on together (e.g.
      oracle and DAgger trajectories; R2R and RxR); `max_trajectories`: use only the first N of
      each; `cache`: the feature cache folder of each root (optional; one per root when a list).
    - `freeze_vision`: keep the VLM vision tower fixed.
    - `heads_only`: train the sub-goal and instruction-match heads alone (at least one weight > 0);
      every other parameter stays fixed, so the policy's actions are exactly its init's. A head
      read as a decision rule (e.g. the goal-distance head on the learner's own walks) is trained
      this way without changing the walk it is scored on. An `--init` policy whose head predicts
      another target gets a fresh head of this one in its place (only with `heads_only`).
    - `class_balance`: exponent p of the per-sample loss weight `w_a ∝ (1 / freq_a)^p` of the sample's
      first target action a (frequencies over the training samples, weights normalised to mean 1
      over them): 0 is plain cross-entropy; 1 weighs the four actions equally. Oracle data is
      mostly MOVE_FORWARD and STOP is one label per trajectory, so plain cross-entropy favours
      the majority action.
    - `repeat`: action name -> how many times each sample whose first action it is enters an
      epoch (e.g. `{"STOP": 8}`); 1 for the others. Oversampling puts the rare action in most
      batches at a moderate weight instead of in few batches at a large one; `class_balance`
      then weighs the frequencies after repetition.
    - `data_weights`: how many times each sample of each `data` root enters an epoch (one integer
      >= 1 per root, in order; empty: once each), multiplied with `repeat`: a root weighed N
      times is loaded once, where passing it N times loads it N times.
    - `subgoal_weight`: weight of the auxiliary sub-goal loss (a per-frame route target at every
      turn; `adageovln.envs.world.subgoals`), added to the action loss; > 0 gives the policy a
      sub-goal head (`PolicyConfig.subgoal_classes`) and needs the target's per-frame field in
      every trajectory. 0: no auxiliary loss.
    - `weighted_windows_only`: from a trajectory that carries `frame_weights` (`mark-partings`),
      train only on its samples holding a frame whose weight is not 1 (the windows around a
      parting); trajectories without them keep every sample (`StepSamples(weighted_only=...)`).
    - `subgoal_target`: which target ("rooms": the room the route enters next, `subgoal_rooms`;
      "turns": the turns still needed to face the route 1 m ahead, `route_turns`; "distance": the
      geodesic distance to the goal in bins, `goal_distance_bins`; "here": the room the agent stands
      in, `here_rooms`; "goal_view": whether the frame sees the goal landmark within 3 m, `goal_in_view`;
      "door_next": whether the doorway in view opens into the route's next room type, `door_next`).
    - `match_weight`: weight of the instruction-match loss (`adageovln.training.instruction_match`:
      a share `match_fraction` of the samples is shown a second time with another path's
      instruction, actions unsupervised, and a two-class head at every scored turn tells own from
      other); > 0 gives the policy a match head. `match_negatives`: where the other instruction
      comes from ("siblings", "scene" or "both", `MATCH_NEGATIVES`); `match_delay`: frames after a
      sibling parting before turns are scored. 0: no match loss.
    - `room_hints`: every turn's query names the room the agent stands in (`ROOM_HINT_TEMPLATE`
      with the world's room types; the trajectories need per-frame `here_rooms`), switched on in
      the processor of a new or an `init` policy; `room_weight`: the weight of each turn's room
      name as a training target (the policy learns to name it from the frames, as the Agent then
      does), 0 to show the true room without teaching it (an oracle's hints). `room_source`
      "next": the hint names the room the route enters next instead (`NEXT_ROOM_HINT_TEMPLATE`,
      per-frame `subgoal_rooms`), what the instruction's rooms say when read perfectly.
    - `step_hints`: every turn's query ends with the index of its frame in the episode
      (`STEP_HINT_TEMPLATE`), switched on in the processor of a new or an `init` policy: a window
      then knows how far the agent has come, which its memory frames alone do not say.
    """

    policy_preset: str = "small"
    mapping: str | tuple = "hierarchical"
    text_layers: str = "hybrid"
    processor: dict = field(default_factory=lambda: {"num_history": 4})
    fusion: dict = field(default_factory=dict)
    vlm_path: str | None = None
    gfm: str | None = None
    init: str | None = None
    init_processor: dict = field(default_factory=dict)
    data: str | list = ""
    max_trajectories: int | None = None
    cache: str | list | None = None
    freeze_vision: bool = False
    heads_only: bool = False
    class_balance: float = 0.0
    repeat: dict = field(default_factory=dict)
    data_weights: list = field(default_factory=list)
    subgoal_weight: float = 0.0
    subgoal_target: str = "rooms"
    weighted_windows_only: bool = False
    match_weight: float = 0.0
    match_fraction: float = 0.5
    match_negatives: str = "both"
    match_delay: int = 4
    room_hints: bool = False
    room_weight: float = 1.0
    room_source: str = "here"
    step_hints: bool = False
    optim: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-3, warmup_steps=20, weight_decay=0.01))
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(max_steps=200, global_batch=8, save_every=20, log_every=10))


SFT_PRESETS = {
    # the small VLM trains from scratch: nothing to preserve, so the fusion branches start active
    # (s_m = 0.5 instead of the zero start that keeps a pretrained VLM unchanged); STOP is ~2% of
    # the oracle's labels, hence the class-balanced loss
    "small": lambda: SFTConfig(fusion={"scale_init": 0.5}, class_balance=0.5,
                               optim=OptimConfig(lr=5e-4, warmup_steps=50, weight_decay=0.01),
                               loop=LoopConfig(max_steps=1600, global_batch=8, save_every=100, log_every=10)),
    "tiny": lambda: SFTConfig(policy_preset="tiny", processor={"num_history": 2}, optim=OptimConfig(lr=1e-3, warmup_steps=1),
                              loop=LoopConfig(max_steps=4, global_batch=4, save_every=2, log_every=1)),
    # paper §IV-A: all Qwen3.5-4B parameters + fusion, VGGT-1B frozen, R2R + RxR, 8 GPUs (FSDP), bf16
    "full": lambda: SFTConfig(policy_preset="full", processor={"num_history": 8},
                              optim=OptimConfig(lr=2e-5, warmup_steps=500, weight_decay=0.0),
                              loop=LoopConfig(max_steps=20000, global_batch=64, grad_accum=2, save_every=500, dtype="auto")),
}


def sft_preset(name: str) -> SFTConfig:
    return preset_lookup(SFT_PRESETS, name, "train preset")()


def data_sources(data: str | list, cache: str | list | None) -> list[tuple[str, str | None]]:
    """(trajectory root, feature cache or None) pairs of `SFTConfig.data` / `cache`."""
    roots = [data] if isinstance(data, str) else list(data)
    if not roots or not all(roots):
        raise ValueError(f"SFTConfig.data needs a trajectory root or a list of them, got {data!r}")
    caches = [None] * len(roots) if cache is None else [cache] if isinstance(cache, str) else list(cache)
    if len(caches) != len(roots):
        raise ValueError(f"SFTConfig.cache must name one feature cache per data root: {len(roots)} roots {roots}, "
                         f"caches {cache!r}")
    return list(zip(roots, caches, strict=True))


def sample_weights(weights: list, part_sizes: list[int]) -> list[int]:
    """Per sample (parts in order, `part_sizes[k]` samples from data root k) its root's weight of
    `SFTConfig.data_weights` (all 1 when `weights` is empty)."""
    weights = weights or [1] * len(part_sizes)
    if len(weights) != len(part_sizes) or not all(isinstance(w, int) and not isinstance(w, bool) and w >= 1
                                                  for w in weights):
        raise ConfigError(f"SFTConfig.data_weights must be one integer >= 1 per data root ({len(part_sizes)} roots), got "
                          f"{weights!r}: give --data-weights as many counts as --data roots, or none")
    return [w for w, size in zip(weights, part_sizes, strict=True) for _ in range(size)]


def build_policy(config: SFTConfig, instructions: list[str]):
    """The policy to fine-tune: from `init`, or the preset with the frozen GFM of `gfm`."""
    from adageovln.policy import AdaGeoVLNPolicy

    if config.init:
        if config.text_layers != "hybrid":
            raise ConfigError(f"SFTConfig.text_layers={config.text_layers!r} builds a VLM from scratch, but init "
                              f"{config.init!r} brings its own layers: drop one of the two")
        if config.processor.get("turn_style", "chat") != "chat":
            raise ConfigError(f"SFTConfig.processor turn_style={config.processor['turn_style']!r} builds a policy from "
                              f"scratch, but init {config.init!r} keeps its own turns: drop one of the two")
        policy = AdaGeoVLNPolicy.from_pretrained(config.init)
        fields = {**config.init_processor, **hint_fields(config)}
        if fields:
            from adageovln.policy.processor import Processor

            processor_config = dataclasses.replace(policy.processor.config, **fields)
            policy.processor = Processor(processor_config, policy.processor.tokenizer)
        return policy
    gfm = None
    if config.gfm:
        from adageovln.geometry import VGGT

        gfm = VGGT.from_pretrained(config.gfm)
    torch.manual_seed(config.loop.seed)
    return AdaGeoVLNPolicy.from_preset(
        config.policy_preset, config.mapping, gfm=gfm, vlm_path=config.vlm_path,
        corpus=instructions if config.policy_preset != "full" else (),
        processor={**config.processor, **hint_fields(config)}, fusion=dict(config.fusion),
        text_layers=config.text_layers,
    )


# what each turn's query says with `SFTConfig.room_hints` (`ProcessorConfig.room_template`) and
# `SFTConfig.step_hints` (`ProcessorConfig.step_template`)
ROOM_HINT_TEMPLATE = " You are in the {room}."
NEXT_ROOM_HINT_TEMPLATE = " Next: the {room}."  # room_source "next"
STEP_HINT_TEMPLATE = " Step {step}."


def hint_fields(config: SFTConfig) -> dict:
    """The processor fields `room_hints` (with `room_source`) and `step_hints` set: the room
    template, the world's room types as names and the room's source, the step template."""
    if config.room_source not in ROOM_HINT_FIELDS:
        raise ConfigError(f"SFTConfig.room_source must be one of {list(ROOM_HINT_FIELDS)}, got {config.room_source!r}")
    if config.room_source != "here" and not config.room_hints:
        raise ConfigError(f"SFTConfig.room_source={config.room_source!r} says which room the room hints name, but "
                          "room_hints is off: add --room-hints, or drop --room-source")
    template = NEXT_ROOM_HINT_TEMPLATE if config.room_source == "next" else ROOM_HINT_TEMPLATE
    fields = ({"room_template": template, "room_names": list(ROOM_TYPES), "room_source": config.room_source}
              if config.room_hints else {})
    return {**fields, "step_template": STEP_HINT_TEMPLATE} if config.step_hints else fields


class LogitsCapture:
    """Captures the VLM's output logits of each forward (a forward hook on `lm_head`), detached."""

    def __init__(self, head: torch.nn.Module) -> None:
        self.logits: torch.Tensor | None = None
        self._handle = head.register_forward_hook(self._hook)

    def _hook(self, module, inputs, output) -> None:
        self.logits = output.detach()

    def close(self) -> None:
        self._handle.remove()


class SFTTask:
    """The `training.loop.Task` of policy SFT (loss units: answer tokens)."""

    def __init__(self, config: SFTConfig, policy=None, validator: Callable | None = None) -> None:
        self.config = config
        sources = data_sources(config.data, config.cache)
        datasets = [Trajectories(root) for root, _ in sources]
        if config.max_trajectories is not None:
            for trajectories in datasets:
                trajectories.entries = trajectories.entries[: config.max_trajectories]
        if policy is None:
            policy = build_policy(config, [t for d in datasets for e in d.entries for t in e.instructions])
        if config.room_weight < 0:
            raise ConfigError(f"room_weight must be >= 0 (0 = room hints shown, not taught), got {config.room_weight}")
        if config.subgoal_weight < 0:
            raise ConfigError(f"subgoal_weight must be >= 0 (0 = no sub-goal loss), got {config.subgoal_weight}")
        if config.subgoal_target not in SUBGOAL_FIELDS:
            raise ConfigError(f"subgoal_target must be one of {sorted(SUBGOAL_FIELDS)}, got {config.subgoal_target!r}")
        if config.subgoal_weight > 0:
            words = [ROOM_NAMES[room] for room in ROOM_TYPES] if config.subgoal_target == "room_words" else None
            policy.add_subgoal_head(subgoal_classes(config.subgoal_target), config.subgoal_target, words,
                                    replace=config.heads_only)
        if config.match_weight < 0:
            raise ConfigError(f"match_weight must be >= 0 (0 = no instruction-match loss), got {config.match_weight}")
        if config.match_weight > 0:
            policy.add_match_head()
        self.model = self.policy = policy
        if config.freeze_vision:
            policy.vlm.model.visual.requires_grad_(False)
        if config.heads_only:
            freeze_all_but_heads(policy)
        self.samples = ConcatSamples([
            StepSamples(trajectories, policy, FeatureCache(cache) if cache else None, seed=config.loop.seed,
                        subgoals=config.subgoal_target if config.subgoal_weight > 0 else None,
                        weighted_only=config.weighted_windows_only)
            for trajectories, (_, cache) in zip(datasets, sources, strict=True)
        ])
        self.turn_firsts = [[turn[0] for turn in self.samples.turns(i)] for i in range(len(self.samples))]
        weights = sample_weights(config.data_weights, [len(p) for p in self.samples.parts])
        self.index = repeated_index(self.turn_firsts, config.repeat, weights)
        self.action_weights = action_weights([a for i in self.index for a in self.turn_firsts[i]], config.class_balance)
        self.match = None
        if config.match_weight > 0:
            try:
                negatives = match_negatives(self.samples.entries, config.match_negatives, config.match_delay)
                self.match = MatchPlan(negatives, self.samples.turn_frames, config.match_fraction, config.loop.seed)
            except ValueError as error:
                raise ConfigError(str(error)) from None
            if not any(n is not None for n in negatives):
                raise ConfigError(f"match_weight > 0 but no trajectory has a negative under match_negatives "
                                  f"{config.match_negatives!r}: train with the siblings' trajectories among the data roots "
                                  "(siblings) or with several paths per house (scene)")
        self.validator = validator
        self._capture = LogitsCapture(policy.vlm.lm_head)
        self._match_capture = LogitsCapture(policy.match_head) if self.match is not None else None
        first = [p[0] for p in policy.processor.action_pieces(0)]
        self._first_tokens = torch.tensor(first)

    def parameters(self) -> list[torch.nn.Parameter]:
        return self.policy.trainable_parameters()

    def num_samples(self) -> int:
        """Samples per epoch, repetitions included (`index` maps them to step or window samples)."""
        return len(self.index)

    def _turn_weights(self, sample: int) -> list[float]:
        """Per turn: the class-balance weight of its first label times its frame's `frame_weights` entry."""
        frames = self.samples.turn_frame_weights(sample)
        return [float(self.action_weights[a]) * f for a, f in zip(self.turn_firsts[sample], frames, strict=True)]

    def units(self, indices: list[int], positions: list[int]) -> float:
        """Supervised answer tokens of these samples, each turn's counted with its class-balance weight."""
        targets = self.policy.processor.answer_targets
        total = 0.0
        for i, position in zip(indices, positions, strict=True):
            sample = self.index[i]
            turns, answers = self.samples.turns(sample), self.samples.answers(sample)
            total += sum(w * sum(t != -100 for t in targets(labels, shown))
                         for w, labels, shown in zip(self._turn_weights(sample), turns, answers, strict=True))
            if self.policy.processor.room_hints:  # each turn's room name
                total += self.config.room_weight * len(turns)
            drawn = self.match.draw(sample, position) if self.match is not None else None
            if drawn is not None:  # the own copy's and the other copy's scored turns
                total += 2 * self.config.match_weight * sum(drawn[1])
        return float(total)

    def micro_loss(self, module, indices: list[int], positions: list[int]):
        indices = [self.index[i] for i in indices]
        examples, negatives = [], []
        for i, p in zip(indices, positions):
            example = self.samples.example(i, p)
            example["turn_weights"] = self._turn_weights(i)
            examples.append(example)
            if self.match is not None:  # every example carries match targets: the head takes part in each step (DDP)
                drawn = self.match.draw(i, p)
                example["match"] = match_targets(drawn[1] if drawn else [0] * len(example_turns(example)), own=True)
                if drawn is not None:
                    negatives.append(with_other_instruction(example, *drawn))
        batch = self.policy.make_batch(examples + negatives, room_weight=self.config.room_weight)
        batch["subgoal_weight"] = self.config.subgoal_weight
        batch["match_weight"] = self.config.match_weight
        loss = module(batch) * float(objective_units(batch))
        return loss, self._accuracy(batch, examples)

    def _accuracy(self, batch: dict, examples: list[dict]) -> dict[str, float]:
        """First-action hits of `examples`, the batch's first rows (the negative copies after them
        answer another instruction and are not scored)."""
        logits = self._capture.logits
        if logits is None:
            return {}
        scores = turn_action_scores(logits, batch["answer_turns"], self._first_tokens)
        firsts = [t[0] for ex in examples for t in example_turns(ex)]
        out = first_action_hits(scores[: len(firsts)], firsts)
        if self.match is not None:
            out.update(match_hits(self._match_capture.logits, batch["match_targets"]))
        return out

    def save_pretrained(self, folder: Path, state_dict: dict | None = None) -> None:
        self.policy.save_pretrained(folder, state_dict)

    def load_pretrained(self, folder: Path) -> None:
        from safetensors.torch import load_model

        from adageovln.policy.modeling import MODEL_FILE

        load_model(self.policy, str(Path(folder) / MODEL_FILE), strict=True)

    def validate(self, step: int) -> dict[str, float] | None:
        return None if self.validator is None else self.validator(self.policy)


def turn_action_scores(logits: torch.Tensor, answer_turns: torch.Tensor, first_tokens: torch.Tensor) -> torch.Tensor:
    """`[N, 4]` float32: for every turn of every row (rows in order, turns ascending), the logits of
    the four actions' first tokens where the turn's first answer token is predicted (`logits
    [B, T, V]` of a teacher-forced forward, `answer_turns [B, T]` of `make_batch`, -1 outside
    answers). A per-step batch has one turn per row: its first answer position."""
    rows, cols = turn_decision_positions(answer_turns.to(logits.device))
    return logits[rows, cols][:, first_tokens.to(logits.device)].float()


def one_vs_rest_auc(scores: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Per action present with other actions beside it: the ROC AUC of its softmax probability
    (over the four actions, `scores [N, 4]`) for telling its samples from the rest (Mann-Whitney;
    0.5 = no information). It moves before argmax accuracy does, so it shows early learning."""
    probs = scores.softmax(dim=1)
    out = {}
    for a, name in enumerate(ACTION_NAMES):
        auc = rank_auc(probs[:, a], target == a)
        if auc is not None:
            out[name] = auc
    return out


def first_action_hits(scores: torch.Tensor, targets: list[int]) -> dict[str, float]:
    """Hit counts of the first answer token: `scores [B, 4]` (`turn_action_scores`), `targets` the
    rows' first actions; the prediction is the argmax over the four actions. Returns `accuracy` and
    `acc_{ACTION}` sums with their `#count` companions (see `training.loop`)."""
    predicted = scores.argmax(dim=1).cpu()
    target = torch.tensor(targets)
    out: dict[str, float] = {"accuracy": float((predicted == target).sum()), "accuracy#count": float(len(targets))}
    for a, name in enumerate(ACTION_NAMES):
        mask = target == a
        out[f"acc_{name}"] = float((predicted[mask] == a).sum())
        out[f"acc_{name}#count"] = float(mask.sum())
    return out


def per_action_recall(predicted: torch.Tensor, target: torch.Tensor,
                      names: tuple[str, ...] = ACTION_NAMES) -> dict[str, float]:
    """Recall of each class present in `target` (class i named `names[i]`; the actions by
    default), and `balanced_accuracy`, their mean."""
    out = {name: float((predicted[target == a] == a).float().mean()) for a, name in enumerate(names)
           if bool((target == a).any())}
    out["balanced_accuracy"] = sum(out.values()) / len(out)
    return out


def false_stop_rate(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """The share of the labels other than STOP (`target [N]`) that the argmax (`predicted [N]`)
    answers with STOP: the per-decision chance of ending an episode early. Over d decisions a rate r
    ends an episode before its goal with probability 1 - (1 - r)^d (≈ 0.63 for r = 0.028, d = 35)."""
    moving = target != ACTION_NAMES.index("STOP")
    if not bool(moving.any()):
        return 0.0
    return float((predicted[moving] == ACTION_NAMES.index("STOP")).float().mean())


def false_stop_by_window(predicted: torch.Tensor, target: torch.Tensor, window: torch.Tensor) -> dict[str, float]:
    """`val_false_stop_rate_window{w}`: `false_stop_rate` of the labels in each window index `w` of
    their trajectory (`window [N]`: a dialogue window's start step // its length), for the windows
    holding a label other than STOP. A policy that cannot tell how far into the episode a window is
    answers STOP where the later windows' STOP labels lie."""
    moving = target != ACTION_NAMES.index("STOP")
    return {f"val_false_stop_rate_window{int(w)}": false_stop_rate(predicted[window == w], target[window == w])
            for w in torch.unique(window[moving]).tolist()}


def repeat_rates(predicted: torch.Tensor, target: torch.Tensor, previous: torch.Tensor) -> dict[str, float]:
    """How often the argmax (`predicted [N]`) and the label (`target [N]`) repeat the action the
    turn before showed as its answer (`previous [N]`; -1 for a window's first turn, left out):
    `val_repeat_rate` far above `val_label_repeat_rate` is a policy copying its own last action.
    `val_change_accuracy` / `val_repeat_accuracy`: the accuracy on the turns whose label differs
    from / equals that previous answer (a copier scores 0 / 1; the ends of turn runs are changes).
    Empty when no turn has a previous one (per-step samples)."""
    has = previous >= 0
    if not bool(has.any()):
        return {}
    out = {"val_repeat_rate": float((predicted[has] == previous[has]).float().mean()),
           "val_label_repeat_rate": float((target[has] == previous[has]).float().mean())}
    for name, subset in (("change", has & (target != previous)), ("repeat", has & (target == previous))):
        if bool(subset.any()):
            out[f"val_{name}_accuracy"] = float((predicted[subset] == target[subset]).float().mean())
    return out


def marked_accuracy(predicted: torch.Tensor, target: torch.Tensor, marked: torch.Tensor) -> dict[str, float]:
    """`val_marked_accuracy` / `val_marked_labels`: the accuracy and the count of the turns whose
    frame carries a `frame_weights` entry other than 1 (`marked [N]` bool; the frames that
    `mark-partings`, `mark-label-changes` or `mark-looks` weighted, so marking a held-out root scores
    a policy exactly there), and per action label present there its recall and count
    (`val_marked_acc_TURN_LEFT`, `val_marked_labels_TURN_LEFT`, ...). Empty when no turn is marked."""
    if not bool(marked.any()):
        return {}
    predicted, target = predicted[marked], target[marked]
    out = {"val_marked_accuracy": float((predicted == target).float().mean()), "val_marked_labels": float(marked.sum())}
    recall = per_action_recall(predicted, target)
    recall.pop("balanced_accuracy")
    for name, value in recall.items():
        out[f"val_marked_acc_{name}"] = value
        out[f"val_marked_labels_{name}"] = float((target == ACTION_NAMES.index(name)).sum())
    return out


def held_out_validator(data: str | Path, cache: str | Path | None = None, max_samples: int = 256,
                       batch: int = 16, seed: int = 0, weighted_only: bool = False) -> Callable:
    """Periodic SFT validation without an environment: teacher-forced loss and first-action accuracy
    on the step samples of held-out trajectories (`data`, with its feature `cache`), at most
    `max_samples` of them spread evenly over the set. Adds per-action recall `val_acc_{ACTION}`,
    `val_balanced_accuracy`, their mean over the actions present (the majority action alone scores
    1/4), `val_auc_{ACTION}` (`one_vs_rest_auc`), `val_false_stop_rate` (`false_stop_rate`) and, for
    dialogue windows, that rate by window index (`false_stop_by_window`) and `val_repeat_rate` /
    `val_label_repeat_rate` (`repeat_rates`; a learner-driven
    set such as a DAgger root shows how much the policy copies the actions it took), and on a root
    with `frame_weights` the accuracy on the weighted turns (`marked_accuracy`; with `weighted_only`
    only the samples holding such a turn are drawn, as `train --weighted-windows-only`). A policy with a
    sub-goal head, on trajectories with its target (`subgoal_rooms` or `route_turns`), adds
    `subgoal_metrics` (`val_loss` then includes the head's loss at weight 0, i.e. not at all)."""
    trajectories = Trajectories(data)

    def validate(policy) -> dict[str, float]:
        subgoal_kind = subgoal_target_of(policy, trajectories)
        samples = StepSamples(trajectories, policy, FeatureCache(cache) if cache else None, seed=seed, subgoals=subgoal_kind,
                              weighted_only=weighted_only)
        chosen = evenly_spaced_indices(len(samples), max_samples)
        capture = LogitsCapture(policy.vlm.lm_head)
        subgoal_capture = LogitsCapture(policy.subgoal_head) if subgoal_kind is not None else None
        subgoal_scores, subgoal_targets = [], []
        first_tokens = torch.tensor([p[0] for p in policy.processor.action_pieces(0)])
        was_training = policy.training
        policy.eval()
        scores, targets, previous, windows, room_pairs, marked = [], [], [], [], [], []
        window_frames = policy.processor.config.window_frames
        loss_sum = tokens = 0.0
        try:
            with torch.no_grad():
                for start in range(0, len(chosen), batch):
                    indices = chosen[start : start + batch]
                    examples = [samples.example(i, i) for i in indices]
                    marked.extend(w != 1.0 for i in indices for w in samples.turn_frame_weights(i))
                    encoded = policy.make_batch(examples)
                    count = float((encoded["labels"][:, 1:] != -100).sum())
                    loss_sum += float(policy(encoded)) * count
                    tokens += count
                    scores.append(turn_action_scores(capture.logits, encoded["answer_turns"], first_tokens).cpu())
                    targets.extend(t[0] for ex in examples for t in example_turns(ex))
                    previous.extend(p for ex in examples for p in _previous_answers(ex))
                    windows.extend(ex["start_step"] // window_frames for ex in examples
                                   for _ in example_turns(ex))  # each turn's window: its start frame // (W·k)
                    if subgoal_capture is not None:
                        subgoal_scores.append(subgoal_capture.logits.float().cpu())
                        subgoal_targets.append(encoded["subgoal_targets"])
                    if policy.processor.room_hints:
                        room_pairs.append(room_name_predictions(policy.processor, capture.logits, encoded))
        finally:
            capture.close()
            if subgoal_capture is not None:
                subgoal_capture.close()
            policy.train(was_training)
        scores_all, target = torch.cat(scores), torch.tensor(targets)
        predicted = scores_all.argmax(dim=1)
        recall = per_action_recall(predicted, target)
        out = {"val_loss": loss_sum / tokens, "val_accuracy": float((predicted == target).float().mean()),
               "val_labels": float(len(target))}
        out.update(action_cross_entropy(scores_all, target))
        out.update({f"val_acc_{name}": value for name, value in recall.items() if name != "balanced_accuracy"})
        out["val_balanced_accuracy"] = recall["balanced_accuracy"]
        out["val_false_stop_rate"] = false_stop_rate(predicted, target)
        out.update(repeat_rates(predicted, target, torch.tensor(previous)))
        out.update(marked_accuracy(predicted, target, torch.tensor(marked, dtype=torch.bool)))
        if policy.processor.config.prompt_mode == "dialogue":
            out.update(false_stop_by_window(predicted, target, torch.tensor(windows)))
        out.update({f"val_auc_{name}": auc for name, auc in one_vs_rest_auc(scores_all, target).items()})
        if subgoal_scores:
            out.update(subgoal_metrics(torch.cat(subgoal_scores), torch.cat(subgoal_targets), subgoal_kind))
        if room_pairs:
            rooms_predicted, rooms_true = (torch.cat(part) for part in zip(*room_pairs, strict=True))
            out["val_room_accuracy"] = float((rooms_predicted == rooms_true).float().mean())
            names = tuple(policy.processor.config.room_names)
            out["val_room_balanced_accuracy"] = per_action_recall(rooms_predicted, rooms_true, names)["balanced_accuracy"]
            out["val_room_majority"] = float(torch.bincount(rooms_true).max() / len(rooms_true))
        return out

    return validate


def room_name_predictions(processor, logits: torch.Tensor, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """(predicted, true) room classes `[N]` at every room hint of a teacher-forced `batch` (room
    hints on, `room_weight` > 0): the argmax of the language-model `logits [B, T, V]` over the rooms'
    first tokens at the position before each name, as the Agent reads it."""
    labels = batch["labels"].to(logits.device)
    firsts = torch.tensor(processor.room_first_tokens, device=logits.device)
    hint = (labels != -100) & (batch["answer_turns"].to(logits.device) < 0)  # the room names: the labels outside answers
    rows, cols = torch.nonzero(hint, as_tuple=True)
    predicted = logits[rows, cols - 1][:, firsts].argmax(dim=1)
    true = (labels[rows, cols][:, None] == firsts[None]).float().argmax(dim=1)
    return predicted.cpu(), true.cpu()


def freeze_all_but_heads(policy) -> None:
    """`heads_only`: every parameter of `policy` fixed except its sub-goal and match heads; a
    ConfigError when it has neither (nothing would train)."""
    heads = [head for head in (policy.subgoal_head, policy.match_head) if head is not None]
    if not heads:
        raise ConfigError("heads_only trains the sub-goal and match heads alone, but this policy has neither: "
                          "give --subgoal-weight > 0 or --match-weight > 0")
    policy.requires_grad_(False)
    for head in heads:
        head.requires_grad_(True)


def subgoal_metrics(scores: torch.Tensor, target: torch.Tensor, kind: str | None = None) -> dict[str, float]:
    """The sub-goal head's `val_subgoal_accuracy` and `val_subgoal_ce` (nats) on the turns with a
    target (`scores [N, C]`, `target [N]`, -100 = none), beside its trivial baselines: the share of
    the commonest class (`val_subgoal_majority`) and the entropy of the targets' distribution
    (`val_subgoal_entropy`). A two-class head adds `val_subgoal_auc`; a goal-distance head (`kind`
    "distance") adds `val_subgoal_near_auc`, the AUC of its P(goal within the 3 m success radius)
    (`near_goal_probability`) for the turns that are, and their share `val_subgoal_near_share`; a
    `door_next` head adds `val_subgoal_door_auc`, on the turns that face a doorway the AUC of its
    logit of "the route's next room" over "another room" for the doorways that are the route's.
    Empty when no turn has a target."""
    has = target >= 0
    if not bool(has.any()):
        return {}
    scores, target = scores[has].double(), target[has]
    freq = class_frequencies(target, scores.shape[1])
    out = {"val_subgoal_accuracy": float((scores.argmax(dim=1) == target).double().mean()),
           "val_subgoal_ce": float(torch.nn.functional.cross_entropy(scores, target)),
           "val_subgoal_majority": float(freq.max()),
           "val_subgoal_entropy": entropy(freq)}
    if scores.shape[1] == 2:
        out["val_subgoal_auc"] = rank_auc(scores[:, 1] - scores[:, 0], target == 1)
    if kind == "distance":
        near = target < near_goal_bins()
        out["val_subgoal_near_share"] = float(near.double().mean())
        out["val_subgoal_near_auc"] = rank_auc(near_goal_probability(torch.softmax(scores, dim=1)), near)
    if kind == "door_next":
        door = target > 0
        if bool(door.any()):
            out["val_subgoal_door_auc"] = rank_auc(scores[door, 1] - scores[door, 2], target[door] == 1)
    return {k: v for k, v in out.items() if v is not None}


def class_frequencies(target: torch.Tensor, classes: int) -> torch.Tensor:
    """float64 `[classes]`: the share of each class among `target [N]` (ids in [0, classes))."""
    return torch.bincount(target, minlength=classes).double() / len(target)


def entropy(freq: torch.Tensor) -> float:
    """Entropy (nats) of a distribution `freq [C]`; empty classes add nothing."""
    present = freq[freq > 0]
    return float(-(present * present.log()).sum())


def _previous_answers(example: dict) -> list[int]:
    """Per turn of an example (`example_turns` order), the action just before it: the last one the
    turn before showed as its answer (the executed one of a DAgger window), -1 for the first turn."""
    shown = [a[-1] for a in example.get("answers", example_turns(example))]
    return [-1, *shown[:-1]]


def evenly_spaced_indices(total: int, count: int) -> list[int]:
    """At most `count` distinct indices of [0, total) spread evenly, both ends included, ascending."""
    count = min(count, total)
    return sorted({round(i * (total - 1) / max(1, count - 1)) for i in range(count)})


def held_out_answer_spread(policy, data: str | Path, cache: str | Path | None = None, samples: int = 32,
                           seed: int = 0) -> list[float]:
    """`answer_state_spread` per decoder layer over `samples` held-out samples spread evenly over
    the trajectories of `data` (different frames and instructions): can this policy's answer
    position read its prompt? (see `adageovln.policy.diagnostics`)."""
    from adageovln.policy.diagnostics import answer_state_spread

    held_out = StepSamples(Trajectories(data), policy, FeatureCache(cache) if cache else None, seed=seed)
    chosen = evenly_spaced_indices(len(held_out), samples)
    return answer_state_spread(policy, [held_out.example(i, i) for i in chosen])


def action_cross_entropy(scores: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """The first answer token's cross-entropy over the four actions (`scores [N, 4]`, nats) and
    its trivial baseline, the entropy of the labels' own distribution: a policy that learned only
    the label prior scores `val_action_ce` ≈ `val_label_entropy`."""
    ce = torch.nn.functional.cross_entropy(scores.double(), target, reduction="mean")
    return {"val_action_ce": float(ce), "val_label_entropy": entropy(class_frequencies(target, scores.shape[1]))}


def repeated_index(turn_firsts: list[list[int]], repeat: dict, weights: list[int] | None = None) -> list[int]:
    """Sample indices of an epoch: sample i (`turn_firsts[i]`: the first action of each of its
    turns; one turn per step sample) appears as many times as the largest `repeat[name]` of those
    actions (1 if unnamed), times `weights[i]` (its root's `data_weights`; 1 without), in sample
    order."""
    unknown = sorted(set(repeat) - set(ACTION_NAMES))
    if unknown:
        raise KeyError(f"SFTConfig.repeat names unknown actions {unknown}; use {list(ACTION_NAMES)}")
    bad = {k: v for k, v in repeat.items() if not isinstance(v, int) or v < 1}
    if bad:
        raise ValueError(f"SFTConfig.repeat counts must be integers >= 1, got {bad}")
    counts = [repeat.get(name, 1) for name in ACTION_NAMES]
    weights = weights or [1] * len(turn_firsts)
    return [i for i, (firsts, w) in enumerate(zip(turn_firsts, weights, strict=True))
            for _ in range(w * max(counts[a] for a in firsts))]


def action_weights(first_actions: list[int], power: float, num_classes: int = len(ACTION_NAMES)) -> torch.Tensor:
    """`[num_classes]` loss weight per class id (the 4 actions by default): `(1 / freq_a)^power`,
    normalised so that the mean weight over `first_actions` (one per sample) is 1; classes absent
    from the data get weight 0 (never used)."""
    if power < 0:
        raise ValueError(f"class_balance must be >= 0 (0 = plain cross-entropy), got {power}")
    counts = torch.bincount(torch.tensor(first_actions, dtype=torch.long), minlength=num_classes).double()
    present = counts > 0
    weights = torch.zeros(num_classes, dtype=torch.float64)
    weights[present] = (counts.sum() / counts[present]) ** power
    weights *= counts.sum() / (weights * counts).sum()
    return weights.float()


def train_policy(config: SFTConfig, out: str | Path, resume: bool = False, ctx: DistContext | None = None,
                 validator: Callable | None = None, stop_after: int | None = None, end_at: int | None = None,
                 log=print, policy=None):
    """SFT (or resume) into `out`; the final policy is written to `{out}/final` (save_pretrained).

    `end_at`: end at this step (its checkpoint's `model/` is the result; no `final/`), see `loop.train`.
    Returns (task, result); (None, result) for a resume of a run that had finished before, which
    loads nothing (`loop.finished_before`)."""
    out = Path(out)
    ctx = ctx or DistContext()
    run_config = {"command": "train", **config_dict(config)}
    done = finished_before(out, run_config, config.loop.max_steps, ctx, log) if resume else None
    if done is not None:
        return None, done
    task = SFTTask(config, policy=policy, validator=validator)
    save_recipe(config, out, ctx)
    result = train(task, config.optim, config.loop, out, run_config, ctx=ctx, resume=resume,
                   parameters=task.parameters(), stop_after=stop_after, end_at=end_at, log=log)
    done = result.writes_final
    if done and ctx.enabled and ctx.sharding == "fsdp":
        from adageovln.training.distributed import full_state_dict

        full = full_state_dict(task.policy, ctx)
        if ctx.is_main:
            task.save_pretrained(out / "final", state_dict=full)
    elif done and ctx.is_main:
        task.policy.save_pretrained(out / "final")
    if ctx.is_main and done:
        summary = {**result.summary(), "config": dataclasses.asdict(config)}
        (out / "final" / "training_summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return task, result
