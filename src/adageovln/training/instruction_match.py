"""Instruction-match supervision: does this instruction describe the path these frames show?

A dialogue window is shown twice in one batch: with its own instruction (actions supervised as
usual) and with another path's instruction (its actions unsupervised: they answer a different
request). A two-class head at each turn's decision state (`AdaGeoVLNPolicy.match_head`) is trained
to tell the two apart, own = 1 and other = 0, on the same turns of both copies. The frames and the
answers of the two copies are equal, so only the words can decide: the head supervises reading the
instruction at every turn, which the action labels of an oracle path seldom need (the frames
predict them; `adageovln.training.sibling_pairs`). R2R's speaker-follower and matching critics use
the same signal.

Which other instruction (`MATCH_NEGATIVES`):

- "siblings": the path's sibling (`adageovln world siblings`: same start pose, a goal in another
  room), when its trajectory is among the training roots and the two paths' labels part at frame p.
  Up to p the sibling's instruction fits the frames as well as the own one, so only the turns at
  frames ≥ p + `delay` are scored: the frames have followed the own route for `delay` steps and
  contradict the sibling's named rooms.
- "scene": the instruction of another path in the same house (no instruction in common), every
  turn scored. It is easier (the start room often differs already) and covers every trajectory.
- "both": the sibling where a trajectory has one, else another path of its house.

Sample i at data position q gets a negative copy with probability `fraction`, drawn from
(seed, q) like every other per-sample choice, so `units` and `micro_loss` agree and a resumed run
draws the same copies.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from adageovln.constants import MATCH_NEGATIVES
from adageovln.envs.world.sibling_ids import parting_step, scene_of, sibling_key, source_key
from adageovln.training.geometry_clips import position_random


@dataclass(frozen=True)
class Negative:
    """Where a trajectory's negative instructions come from: `instructions` (one is drawn per copy)
    and `first_frame`, the first frame whose turn is scored (p + delay for a sibling, 0 otherwise)."""

    instructions: tuple[str, ...]
    first_frame: int


def match_negatives(entries: list, mode: str, delay: int) -> list[Negative | None]:
    """Per entry of `entries` (`Annotation`s of every training root, in order), its `Negative`
    under `mode` (one of `MATCH_NEGATIVES`), None where it has none; `delay` >= 0 frames past a
    sibling parting before turns are scored."""
    if mode not in MATCH_NEGATIVES:
        raise ValueError(f"match negatives must be one of {MATCH_NEGATIVES}, got {mode!r}")
    if delay < 0:
        raise ValueError(f"match delay must be >= 0 frames after the parting, got {delay}")
    by_id: dict[str, int] = {}
    for k, e in enumerate(entries):
        by_id.setdefault(e.id, k)
    by_scene: dict[str, list[int]] = {}
    for k, e in enumerate(entries):
        by_scene.setdefault(scene_of(e.id), []).append(k)
    out: list[Negative | None] = []
    for e in entries:
        negative = None
        if mode in ("siblings", "both"):
            partner = by_id.get(sibling_key(e.id) or "")
            if partner is None:
                partner = by_id.get(source_key(e.id) or "")
            if partner is not None:
                other = entries[partner]
                step = parting_step(e.step_labels(), other.step_labels())
                if step is not None and step + delay < e.num_frames and not set(other.instructions) & set(e.instructions):
                    negative = Negative(tuple(other.instructions), step + delay)
        if negative is None and mode in ("scene", "both"):
            own = set(e.instructions)
            pool = tuple(dict.fromkeys(t for k in by_scene[scene_of(e.id)] if not own & set(entries[k].instructions)
                                       for t in entries[k].instructions))
            if pool:
                negative = Negative(pool, 0)
        out.append(negative)
    return out


class MatchPlan:
    """Which samples of an SFT epoch get a negative copy, with which instruction and scored turns.

    `negatives`: per trajectory (global entry index) its `Negative` or None; `sample_frames(i)`
    gives sample i's (global entry index, frames of its turns)."""

    def __init__(self, negatives: list[Negative | None], sample_frames, fraction: float, seed: int) -> None:
        if not 0 < fraction <= 1:
            raise ValueError(f"match fraction must be in (0, 1] (the share of samples shown with another instruction), "
                             f"got {fraction}")
        self.negatives = negatives
        self.sample_frames = sample_frames
        self.fraction = fraction
        self.seed = seed

    def draw(self, sample: int, position: int) -> tuple[str, list[int]] | None:
        """(the other instruction, per turn 1 where the turn is scored else 0) for sample `sample`
        at data `position`, or None when it gets no negative copy."""
        entry, frames = self.sample_frames(sample)
        negative = self.negatives[entry]
        if negative is None or frames[-1] < negative.first_frame:
            return None
        if position_random(self.seed, position, "match") >= self.fraction:
            return None
        pick = int(position_random(self.seed, position, "match_instruction") * len(negative.instructions))
        return negative.instructions[pick], [int(f >= negative.first_frame) for f in frames]


def match_targets(scored: list[int], own: bool) -> list[int]:
    """Per turn the head's class (1 own instruction, 0 another's) where `scored`, -100 elsewhere."""
    return [int(own) if s else -100 for s in scored]


def with_other_instruction(example: dict, instruction: str, scored: list[int]) -> dict:
    """The negative copy of a training `example` (`StepSamples.example`): the same frames, features
    and answers under `instruction`, no action, sub-goal or room hint supervised, the `scored`
    turns' match class 0. The tensors are shared with `example`, not copied."""
    turns = len(scored)
    negative = {**example, "instruction": instruction, "turn_weights": [0.0] * turns, "room_weight": 0.0,
                "match": match_targets(scored, own=False)}
    if "subgoals" in example:
        negative["subgoals"] = [-100] * turns
    return negative


def match_hits(logits: torch.Tensor, targets: torch.Tensor) -> dict[str, float]:
    """`match_accuracy` hit count (with its `#count`, see `training.loop`) of the match head's
    argmax (`logits [N, 2]`, one row per turn) on the scored turns of `targets [N]` (-100 = none)."""
    scored = targets >= 0
    predicted = logits.argmax(dim=1).cpu()[scored.cpu()]
    return {"match_accuracy": float((predicted == targets[scored].cpu()).sum()),
            "match_accuracy#count": float(scored.sum())}
