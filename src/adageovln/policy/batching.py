"""Training batches of the policy: examples (per-step samples or dialogue windows) collated into
token rows with their supervised answer targets (`AdaGeoVLNPolicy.forward`'s input)."""

from __future__ import annotations

import torch

from adageovln.policy.processor import Processor


def example_turns(example: dict) -> list[list[int]]:
    """The k actions of each turn of a `make_batch` example (a per-step sample has one turn)."""
    return example["turns"] if "turns" in example else [example["actions"]]


def turn_decision_positions(answer_turns: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(rows, cols) `[N]` of the position whose next-token prediction is each turn's first answer
    token, for every turn of every row (rows in order, turns ascending); `answer_turns [B, T]` of
    `make_batch` (-1 outside answers). A per-step batch has one turn per row."""
    before = torch.nn.functional.pad(answer_turns[:, :-1], (1, 0), value=-1)
    rows, cols = torch.nonzero((answer_turns >= 0) & (answer_turns != before), as_tuple=True)  # row-major
    return rows, cols - 1


def objective_units(batch: dict) -> torch.Tensor:
    """The units `AdaGeoVLNPolicy.forward` averages over (a float scalar): the answer tokens'
    `label_weights` (1 each when absent) plus `match_weight` times the turns `match_targets` scores."""
    labels = batch["labels"][:, 1:]
    weights = batch.get("label_weights")
    answer = (labels != -100).float()
    if weights is not None:
        answer = answer * weights[:, 1:].float()
    units = answer.sum()
    if "match_targets" in batch:
        units = units + float(batch.get("match_weight", 0.0)) * (batch["match_targets"] >= 0).sum()
    return units


def make_batch(processor: Processor, examples: list[dict], room_weight: float = 1.0) -> dict:
    """Collate training examples (right padding).

    An example is a dialogue window (`turns: list[list[int]]`, k target actions per turn,
    optionally `answers`: the actions the sequence shows as each turn's answer when they are not
    the targets, see `Processor.answer_targets`) or a per-step sample (`actions: list[int]`, k
    targets: a window of one turn). Each has
    `instruction: str`, `num_history: int` (memory frames before the first turn), `pixel_values:
    [(num_history + turns) · grid_h · grid_w, 3·T·p·p]` (see `Processor.preprocess`),
    `geometry: {depth: [num_history + turns, grid_h · grid_w, 2C]}` (frames oldest first), and
    optionally `turn_weights: list[float]` (the loss weight of each turn's answer tokens) and
    `subgoals: list[int]` (each turn's sub-goal class, -100 = none; given by every example or by none)
    and `match: list[int]` (each turn's instruction-match class, 1 own / 0 another's / -100 none;
    examples without it score no turn); with room hints (`Processor.room_hints`) `rooms: list[int]`,
    each turn's room class: the query shows it, and its name's first token is a target of weight
    `room_weight` (an example's own `room_weight` entry wins; 0: shown, not supervised); with step
    hints (`Processor.step_hints`) `start_step: int`, the first turn's frame index.
    Returns input_ids / attention_mask / labels `[B, T]`, `label_weights: float [B, T]`
    (0 where a token is not supervised: outside answers, and the unsupervised rest of an answer), `answer_turns: [B, T]` (turn index of each answer token, -1 elsewhere),
    the concatenated pixel values and geometry, and `num_images`.
    """
    rows, owners, room_marks, targets, num_images = [], [], [], [], 0
    for ex in examples:
        turns = example_turns(ex)
        answers = ex.get("answers", turns)
        ids, owner, room_at = processor.encode_dialogue(ex["instruction"], ex["num_history"], answers, ex.get("rooms"),
                                                        ex.get("start_step"))
        rows.append(ids)
        owners.append(owner)
        room_marks.append([(at, processor.room_first_tokens[room]) for at, room in zip(room_at, ex.get("rooms", []))])
        # the answer tokens' targets, turn after turn, as they stand in the row
        targets.append([t for labels, shown in zip(turns, answers, strict=True)
                        for t in processor.answer_targets(labels, shown)])
        num_images += ex["num_history"] + len(turns)
    length = max(len(r) for r in rows)
    pad = processor.tokenizer.token_id("<|endoftext|>")
    input_ids = torch.full((len(rows), length), pad, dtype=torch.long)
    label_ids = torch.full((len(rows), length), -100, dtype=torch.long)
    answer_turns = torch.full((len(rows), length), -1, dtype=torch.long)
    label_weights = torch.zeros((len(rows), length))
    attention = torch.zeros((len(rows), length), dtype=torch.long)
    for i, (ids, owner, target, ex) in enumerate(zip(rows, owners, targets, examples)):
        row, turn = torch.tensor(ids), torch.tensor(owner)
        input_ids[i, : len(ids)] = row
        label_ids[i, : len(ids)][turn >= 0] = torch.tensor(target)
        answer_turns[i, : len(ids)] = turn
        weights = torch.tensor([float(w) for w in ex.get("turn_weights", [1.0] * (int(turn.max()) + 1))])
        supervised = label_ids[i, : len(ids)] != -100
        label_weights[i, : len(ids)] = torch.where(supervised, weights[turn.clamp_min(0)], 0.0)
        weight = float(ex.get("room_weight", room_weight))
        if weight > 0:
            for at, token in room_marks[i]:
                label_ids[i, at], label_weights[i, at] = token, weight
        attention[i, : len(ids)] = 1
    depths = examples[0]["geometry"].keys()
    with_subgoals = ["subgoals" in ex for ex in examples]
    if any(with_subgoals) and not all(with_subgoals):
        raise ValueError("make_batch: some examples carry subgoals and some do not; give every example its subgoals or none")
    extra = {"subgoal_targets": torch.tensor([s for ex in examples for s in ex["subgoals"]], dtype=torch.long)} \
        if all(with_subgoals) else {}
    if any("match" in ex for ex in examples):
        extra["match_targets"] = torch.tensor([m for ex in examples
                                               for m in ex.get("match", [-100] * len(example_turns(ex)))], dtype=torch.long)
    return {
        **extra,
        "input_ids": input_ids,
        "attention_mask": attention,
        "labels": label_ids,
        "label_weights": label_weights,
        "answer_turns": answer_turns,
        "pixel_values": torch.cat([ex["pixel_values"] for ex in examples]),
        "num_images": num_images,
        "geometry": {d: torch.cat([ex["geometry"][d] for ex in examples]) for d in depths},
    }
