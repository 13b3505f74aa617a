"""Room hints (issue 17, session 21): every turn's query names the room the agent stands in, the
SFT task supervises the name and counts it in its units, validation scores it, and an `init`
policy can be switched to them."""

from __future__ import annotations

import json

import pytest
import torch

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.envs.world.house import ROOM_TYPES
from adageovln.errors import ConfigError, DatasetError
from adageovln.policy.batching import objective_units
from adageovln.policy.processor import ProcessorConfig
from adageovln.training.loop import LoopConfig
from adageovln.training.sft import (
    NEXT_ROOM_HINT_TEMPLATE,
    ROOM_HINT_TEMPLATE,
    SFTTask,
    held_out_validator,
    sft_preset,
    train_policy,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

WINDOW = 3


def _rooms_of(frames: int) -> list[int]:
    """here_rooms of a synthetic trajectory: two frames in each room type, in order."""
    return [(i // 2) % len(ROOM_TYPES) for i in range(frames)]


def _next_rooms_of(frames: int) -> list[int]:
    """subgoal_rooms of a synthetic trajectory: the room type after each frame's here_rooms."""
    return [(r + 1) % len(ROOM_TYPES) for r in _rooms_of(frames)]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("room_hint_data")
    write_synthetic(root, num_trajectories=3, frames=7, size=64)
    path = root / "annotations.json"
    entries = json.loads(path.read_text())
    for e in entries:
        e["here_rooms"] = _rooms_of(len(e["actions"]))
        e["subgoal_rooms"] = _next_rooms_of(len(e["actions"]))
    path.write_text(json.dumps(entries))
    return root


def _config(data, room_weight=1.0, **fields):
    config = sft_preset("tiny")
    config.data = str(data)
    config.fusion = {"scale_init": 0.5}
    config.processor = {"num_history": 2, "prompt_mode": "dialogue", "window_turns": WINDOW}
    config.room_hints, config.room_weight = True, room_weight
    config.loop = LoopConfig(max_steps=2, global_batch=2, save_every=0, log_every=1)
    for key, value in fields.items():
        setattr(config, key, value)
    return config


def test_room_hints_show_each_turns_room_and_the_units_count_its_name(data):
    task = SFTTask(_config(data, room_weight=0.5))
    processor = task.policy.processor
    assert processor.room_hints and processor.config.room_template == ROOM_HINT_TEMPLATE
    assert processor.config.room_names == list(ROOM_TYPES)
    example = task.samples.example(1, 0)  # the first trajectory's second window: frames 3..5
    assert example["rooms"] == _rooms_of(7)[3:6]
    indices, positions = [0, 1, 2], [0, 1, 2]
    examples = [task.samples.example(task.index[i], p) for i, p in zip(indices, positions, strict=True)]
    for i, ex in zip(indices, examples, strict=True):
        ex["turn_weights"] = task._turn_weights(task.index[i])
    batch = task.policy.make_batch(examples, room_weight=0.5)
    names = (batch["labels"] != -100) & (batch["answer_turns"] < 0)
    assert int(names.sum()) == sum(len(ex["turns"]) for ex in examples)
    assert torch.all(batch["label_weights"][names] == 0.5)
    assert task.units(indices, positions) == pytest.approx(float(objective_units(batch)))


def test_a_few_steps_teach_the_room_names(data):
    task = SFTTask(_config(data, room_weight=1.0))
    policy = task.policy.train()
    batch = policy.make_batch([task.samples.example(i, i) for i in range(len(task.samples))])
    names = (batch["labels"] != -100) & (batch["answer_turns"] < 0)
    only_rooms = {**batch, "label_weights": names.float()}
    with torch.no_grad():
        before = float(policy(only_rooms))
    opt = torch.optim.AdamW(task.parameters(), lr=3e-3)
    for _ in range(8):
        opt.zero_grad()
        policy(batch).backward()
        opt.step()
    with torch.no_grad():
        assert float(policy(only_rooms)) < before


def test_validation_scores_the_room_names_beside_their_majority(data):
    policy = SFTTask(_config(data)).policy
    result = held_out_validator(data, max_samples=9, batch=3)(policy)
    assert 0 <= result["val_room_accuracy"] <= 1 and 0 <= result["val_room_balanced_accuracy"] <= 1
    # 3 trajectories × 7 frames of rooms 0,0,1,1,2,2,3: the majority room holds 2 of 7
    assert result["val_room_majority"] == pytest.approx(2 / 7)


def test_an_init_policy_is_switched_to_room_hints_and_bad_input_is_refused(data, tmp_path):
    plain = _config(data)
    plain.room_hints = False
    task, _ = train_policy(plain, tmp_path / "plain", log=lambda m: None)
    assert not task.policy.processor.room_hints
    switched = SFTTask(_config(data, init=str(tmp_path / "plain" / "final")))
    assert switched.policy.processor.room_hints
    assert switched.samples.example(0, 0)["rooms"] == _rooms_of(7)[:WINDOW]
    with pytest.raises(ConfigError, match="room_weight must be >= 0"):
        SFTTask(_config(data, room_weight=-1.0))
    write_synthetic(tmp_path / "bare", num_trajectories=1, frames=4, size=64)
    with pytest.raises(DatasetError, match="no per-frame here_rooms.*relabel-stop"):
        SFTTask(_config(tmp_path / "bare"))


def test_next_room_hints_name_the_room_the_route_enters_next(data, tmp_path):
    task = SFTTask(_config(data, room_weight=0.0, room_source="next"))
    config = task.policy.processor.config
    assert (config.room_template, config.room_source) == (NEXT_ROOM_HINT_TEMPLATE, "next")
    assert task.samples.example(1, 0)["rooms"] == _next_rooms_of(7)[3:6]  # not here_rooms
    task.policy.save_pretrained(tmp_path / "next")
    from adageovln.policy import AdaGeoVLNPolicy

    assert AdaGeoVLNPolicy.from_pretrained(tmp_path / "next").processor.config.room_source == "next"
    with pytest.raises(ConfigError, match="room_source='next'.*room_hints is off"):
        SFTTask(_config(data, room_hints=False, room_source="next"))
    with pytest.raises(ConfigError, match="room_source must be one of"):
        SFTTask(_config(data, room_source="there"))
    with pytest.raises(ValueError, match="room_source must be one of"):
        ProcessorConfig(room_source="there")
    assert ProcessorConfig().room_source == "here"  # what a processor saved before the field names
