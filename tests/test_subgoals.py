"""The sub-goal target and head (issue 17): per-frame rooms the route enters next, their collection
in the world, and the policy's auxiliary loss, its validation metrics and its checkpoint."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.envs.world.house import ROOM_TYPES, House, Room
from adageovln.envs.world.subgoals import subgoal_rooms
from adageovln.errors import DatasetError
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.training.loop import LoopConfig
from adageovln.training.sft import SFTTask, held_out_validator, sft_preset, subgoal_metrics

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BEDROOM, HALL, KITCHEN = ROOM_TYPES.index("bedroom"), ROOM_TYPES.index("hallway"), ROOM_TYPES.index("kitchen")


def _house() -> House:
    """Three rooms side by side along x: bedroom [0, 2), hallway [2, 4), kitchen [4, 6]."""
    rooms = [Room(i, kind, (2.0 * i, 0.0, 2.0 * i + 1.98, 2.0), "plain", (1, 1, 1), "plain", (1, 1, 1))
             for i, kind in enumerate(("bedroom", "hallway", "kitchen"))]
    return House("h", 6.0, 2.0, 2.5, rooms, [], [], [])


def _points(xs) -> np.ndarray:
    return np.array([[x, 0.0, 1.0] for x in xs])


def test_subgoal_is_the_next_room_of_the_route_then_the_goal_room():
    route = _points(np.arange(0.25, 5.8, 0.25))  # bedroom -> hallway -> kitchen (one point in the wall gap)
    agent = _points([0.3, 1.0, 1.9, 2.5, 3.5, 4.2, 5.5])
    assert subgoal_rooms(_house(), route, agent) == [HALL, HALL, HALL, KITCHEN, KITCHEN, KITCHEN, KITCHEN]
    # a route that comes back: progress is monotone, so the return leg's frames aim at the bedroom again
    there_and_back = _points([*np.arange(0.25, 3.6, 0.25), *np.arange(3.5, 0.2, -0.25)])
    walk = _points([0.5, 1.5, 2.5, 3.5, 3.0, 2.5, 1.5])
    assert subgoal_rooms(_house(), there_and_back, walk) == [HALL, HALL, BEDROOM, BEDROOM, BEDROOM, BEDROOM, BEDROOM]


def test_a_lost_agent_aims_at_the_routes_next_room():
    route = _points(np.arange(0.25, 3.9, 0.25))  # bedroom -> hallway
    lost = _points([5.0])  # in the kitchen, off the route: it must go back to the hallway
    assert subgoal_rooms(_house(), route, lost) == [HALL]
    with pytest.raises(ValueError, match="at least one waypoint"):
        subgoal_rooms(_house(), np.zeros((0, 3)), lost)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Synthetic dialogue-ready trajectories with per-frame sub-goal rooms (class = frame index mod 7)."""
    root = tmp_path_factory.mktemp("subgoal_data")
    write_synthetic(root, num_trajectories=3, frames=5, size=64)
    path = root / "annotations.json"
    entries = json.loads(path.read_text())
    for e in entries:
        e["subgoal_rooms"] = [i % len(ROOM_TYPES) for i in range(len(e["actions"]))]
    path.write_text(json.dumps(entries))
    return root


def _config(data, weight: float):
    config = sft_preset("tiny")
    config.data = str(data)
    config.fusion = {"scale_init": 0.5}
    config.processor = {"num_history": 2, "prompt_mode": "dialogue", "window_turns": 3}
    config.subgoal_weight = weight
    config.loop = LoopConfig(max_steps=2, global_batch=2, save_every=0, log_every=1)
    return config


def test_the_subgoal_loss_adds_to_the_action_loss_and_trains_the_head(data):
    task = SFTTask(_config(data, weight=0.5))
    policy = task.policy.train()
    assert policy.config.subgoal_classes == len(ROOM_TYPES)
    examples = [task.samples.example(i, i) for i in (0, 1)]
    assert examples[0]["subgoals"] == [0, 1, 2]  # frames 0..2 of the first window
    batch = policy.make_batch(examples)
    assert batch["subgoal_targets"].tolist() == [s for ex in examples for s in ex["subgoals"]]
    action_only = float(policy({**batch, "subgoal_weight": 0.0}).detach())
    both = policy({**batch, "subgoal_weight": 0.5})
    aux = (float(both) - action_only) / 0.5
    assert aux > 0 and math.isfinite(aux)
    both.backward()
    assert policy.subgoal_head.weight.grad.abs().sum() > 0
    # a few steps on the head's target lower its loss
    opt = torch.optim.AdamW(task.parameters(), lr=3e-3)
    for _ in range(5):
        opt.zero_grad()
        policy({**batch, "subgoal_weight": 1.0}).backward()
        opt.step()
    with torch.no_grad():
        after = (float(policy({**batch, "subgoal_weight": 1.0})) - float(policy({**batch, "subgoal_weight": 0.0})))
    assert after < aux


def test_the_subgoal_head_round_trips_and_old_policies_load_without_it(data, tmp_path):
    task = SFTTask(_config(data, weight=1.0))
    task.policy.save_pretrained(tmp_path / "with")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "with")
    assert torch.equal(loaded.subgoal_head.weight, task.policy.subgoal_head.weight)
    plain = SFTTask(_config(data, weight=0.0)).policy
    assert plain.subgoal_head is None and plain.config.subgoal_classes == 0
    with pytest.raises(ValueError, match="has 7 classes, not 3"):
        loaded.add_subgoal_head(3)


def test_validation_reports_the_subgoal_accuracy_beside_its_baselines(data):
    policy = SFTTask(_config(data, weight=1.0)).policy
    result = held_out_validator(data, max_samples=6, batch=3)(policy)
    assert 0 <= result["val_subgoal_accuracy"] <= 1 and result["val_subgoal_ce"] > 0
    # targets are frame index mod 7 over 5-frame trajectories: windows of 3 turns -> classes 0..4
    assert result["val_subgoal_majority"] == pytest.approx(1 / 5)
    scores = torch.tensor([[2.0, 0.0], [0.0, 2.0], [2.0, 0.0], [0.0, 0.0]])
    metrics = subgoal_metrics(scores, torch.tensor([0, 1, 1, -100]))
    assert metrics["val_subgoal_accuracy"] == pytest.approx(2 / 3)
    assert metrics["val_subgoal_majority"] == pytest.approx(2 / 3)
    assert metrics["val_subgoal_entropy"] == pytest.approx(-(1 / 3 * math.log(1 / 3) + 2 / 3 * math.log(2 / 3)))
    assert subgoal_metrics(scores, torch.full((4,), -100)) == {}


def test_trajectories_without_subgoal_rooms_are_one_clear_error(tmp_path):
    write_synthetic(tmp_path, num_trajectories=1, frames=4, size=64)
    with pytest.raises(DatasetError, match="no per-frame subgoal_rooms"):
        SFTTask(_config(tmp_path, weight=1.0))
