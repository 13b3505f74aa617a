"""The sub-goal targets and head (issue 17): per-frame rooms the route enters next and turns still
needed to face the route, and the policy's auxiliary loss, its validation metrics and its checkpoint."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.envs.world.house import ROOM_TYPES, House, Room
from adageovln.envs.world.subgoals import (
    GOAL_DISTANCE_EDGES_M,
    NextRoomOracle,
    goal_distance_bins,
    near_goal_bins,
    near_goal_probability,
    route_turns,
    subgoal_classes,
    subgoal_rooms,
)
from adageovln.errors import ConfigError, DatasetError
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.training.loop import LoopConfig
from adageovln.training.sft import SFTTask, held_out_validator, sft_preset, subgoal_metrics, train_policy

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


def test_the_online_next_room_oracle_gives_the_recorded_targets_frame_by_frame():
    for route, walk in ((_points(np.arange(0.25, 5.8, 0.25)), _points([0.3, 1.0, 1.9, 2.5, 3.5, 4.2, 5.5])),
                        (_points([*np.arange(0.25, 3.6, 0.25), *np.arange(3.5, 0.2, -0.25)]),
                         _points([0.5, 1.5, 2.5, 3.5, 3.0, 2.5, 1.5]))):
        oracle, online = NextRoomOracle(_house(), route), []
        for p in walk:
            oracle.see(p)
            online.append(oracle.room())
        assert online == subgoal_rooms(_house(), route, walk)
    with pytest.raises(RuntimeError, match="before any see"):
        NextRoomOracle(_house(), route).room()


def test_a_lost_agent_aims_at_the_routes_next_room():
    route = _points(np.arange(0.25, 3.9, 0.25))  # bedroom -> hallway
    lost = _points([5.0])  # in the kitchen, off the route: it must go back to the hallway
    assert subgoal_rooms(_house(), route, lost) == [HALL]
    with pytest.raises(ValueError, match="at least one waypoint"):
        subgoal_rooms(_house(), np.zeros((0, 3)), lost)


def test_goal_distance_bins_are_the_edges_at_or_below_the_distance_and_none_when_unreachable():
    assert GOAL_DISTANCE_EDGES_M[:6] == (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)  # fine up to the 3 m success radius
    assert goal_distance_bins([0.0, 0.49, 0.5, 2.9, 3.0, 7.0, 10.0, 42.0, math.inf, math.nan]) == \
        [0, 0, 1, 5, 6, 9, 11, 11, -1, -1]


def test_the_near_goal_probability_sums_the_bins_inside_the_success_radius():
    assert near_goal_bins() == 6 and near_goal_bins(1.0) == 2
    probs = torch.full((2, 12), 1 / 12)
    probs[1] = torch.tensor([0.1, 0.1, 0.1, 0.1, 0.1, 0.05, 0.45, 0, 0, 0, 0, 0.0])
    assert near_goal_probability(probs).tolist() == pytest.approx([0.5, 0.55])
    assert near_goal_probability(probs[1], radius=1.0) == pytest.approx(0.2)
    # the bins counted are exactly those of distances strictly under the radius
    assert max(goal_distance_bins([0.0, 1.0, 2.99])) < near_goal_bins() <= min(goal_distance_bins([3.0, 9.0]))
    with pytest.raises(ValueError, match="not a goal-distance bin edge"):
        near_goal_bins(2.2)


def test_route_turns_count_the_turns_to_face_the_route_ahead():
    route = _points(np.arange(0.25, 5.8, 0.25))  # along +x
    east = -math.pi / 2  # heading h looks along (-sin h, 0, -cos h): -pi/2 faces +x
    turn = math.radians(15)
    poses = [[0.3, 0.0, 1.0, h] for h in (east, east + 2 * turn, east - 3 * turn, 0.0, math.pi / 2, east + 8 * math.pi)]
    # straight on; 2 turns left of the route -> 2 right turns (class 22); 3 right of it -> 3 left turns;
    # facing -z the route is 6 right turns away; facing -x it is behind (12); headings wrap
    assert route_turns(route, poses) == [0, 22, 3, 18, 12, 0]
    # 0.5 m beside the route it aims at the first waypoint 1 m away (x = 2), 26.6° to the right: 2 right turns
    assert route_turns(route, [[1.0, 0.0, 0.5, east]]) == [22]
    # walking it: progress follows, and at the end of the route the direction is undefined (no target)
    assert route_turns(route, [[x, 0.0, 1.0, east] for x in (0.3, 1.5, 3.0, 4.5, 5.6)]) == [0, 0, 0, 0, -1]
    assert subgoal_classes("turns") == 24 and subgoal_classes("turns", 30.0) == 12 and subgoal_classes("rooms") == 7
    assert subgoal_classes("distance") == len(GOAL_DISTANCE_EDGES_M) + 1 and subgoal_classes("goal_view") == 2
    assert subgoal_classes("door_next") == 3
    with pytest.raises(ValueError, match="must be one of"):
        subgoal_classes("doors")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Synthetic dialogue-ready trajectories with per-frame sub-goal rooms (class = frame index mod 7)
    route turns (5, none, 23, repeating), goal-distance bins (11 down to 0), the goal landmark in
    view from frame 2 on and door_next classes 0, 1, 2 repeating."""
    root = tmp_path_factory.mktemp("subgoal_data")
    write_synthetic(root, num_trajectories=3, frames=5, size=64)
    path = root / "annotations.json"
    entries = json.loads(path.read_text())
    for e in entries:
        e["subgoal_rooms"] = [i % len(ROOM_TYPES) for i in range(len(e["actions"]))]
        e["route_turns"] = [[5, -1, 23][i % 3] for i in range(len(e["actions"]))]
        e["goal_distance_bins"] = [max(11 - 3 * i, 0) for i in range(len(e["actions"]))]
        e["goal_in_view"] = [int(i >= 2) for i in range(len(e["actions"]))]
        e["door_next"] = [[0, 1, 2][i % 3] for i in range(len(e["actions"]))]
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
    with pytest.raises(ValueError, match="predicts 'rooms' with 7 classes, not 'rooms' with 3"):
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
    # a two-class head (goal_view) is also ranked: the AUC of its class-1 margin
    two = torch.tensor([0, 1, 1, 0])
    assert subgoal_metrics(torch.tensor([[0.0, 1.0], [0.0, 3.0], [0.0, 2.0], [0.0, 0.0]]), two)["val_subgoal_auc"] == 1.0
    assert subgoal_metrics(torch.tensor([[0.0, 3.0], [0.0, 1.0], [0.0, 2.0], [0.0, 0.0]]), two)["val_subgoal_auc"] == 0.5
    assert "val_subgoal_auc" not in result  # seven classes: no AUC
    # a distance head is ranked by its P(within 3 m): bins 0-5 against 6-11
    near_first = torch.zeros(4, 12)
    near_first[0, 0] = near_first[1, 3] = 4.0  # P(near) high for the two near turns
    distance = subgoal_metrics(near_first, torch.tensor([1, 5, 6, 11]), "distance")
    assert distance["val_subgoal_near_auc"] == 1.0 and distance["val_subgoal_near_share"] == 0.5
    assert subgoal_metrics(near_first, torch.tensor([7, 8, 0, 2]), "distance")["val_subgoal_near_auc"] == 0.0
    assert "val_subgoal_near_auc" not in subgoal_metrics(near_first, torch.tensor([6, 7, 8, 9]), "distance")
    # a door_next head is ranked on the turns facing a doorway: "the route's" (1) against "another" (2)
    door_scores = torch.tensor([[9.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.5]])
    door = subgoal_metrics(door_scores, torch.tensor([0, 1, 2, 1]), "door_next")
    assert door["val_subgoal_door_auc"] == 1.0 and door["val_subgoal_accuracy"] == 1.0
    assert subgoal_metrics(door_scores, torch.tensor([0, 2, 1, 2]), "door_next")["val_subgoal_door_auc"] == 0.0
    assert "val_subgoal_door_auc" not in subgoal_metrics(door_scores, torch.tensor([0, 0, 0, 0]), "door_next")


def test_heads_only_trains_the_head_and_leaves_every_other_weight_as_it_was(data, tmp_path):
    config = _config(data, weight=1.0)
    config.subgoal_target = "distance"
    config.heads_only = True
    task = SFTTask(config)
    assert {id(p) for p in task.parameters()} == {id(p) for p in task.policy.subgoal_head.parameters()}
    before = {k: v.detach().clone() for k, v in task.policy.state_dict().items()}
    train_policy(config, tmp_path / "run", policy=task.policy, log=lambda m: None)
    after = AdaGeoVLNPolicy.from_pretrained(tmp_path / "run" / "final").state_dict()
    changed = {k for k, v in before.items() if not torch.equal(v, after[k])}
    assert changed and all(k.startswith("subgoal_head.") for k in changed)
    config.subgoal_weight = 0.0
    with pytest.raises(ConfigError, match="heads_only.*neither.*--subgoal-weight"):
        SFTTask(config)


def test_a_heads_only_run_replaces_a_head_of_another_target_and_a_full_run_refuses_it(data):
    rooms = SFTTask(_config(data, weight=1.0)).policy  # a head of the default target: 7 room classes
    assert (rooms.config.subgoal_target, rooms.config.subgoal_classes) == ("rooms", 7)
    config = _config(data, weight=1.0)
    config.subgoal_target = "distance"
    with pytest.raises(ValueError, match="predicts 'rooms' with 7 classes, not 'distance' with 12"):
        SFTTask(config, policy=rooms)
    config.heads_only = True
    policy = SFTTask(config, policy=rooms).policy
    assert (policy.config.subgoal_target, policy.config.subgoal_classes) == ("distance", 12)
    assert policy.subgoal_head.out_features == 12 and policy.subgoal_head.weight.requires_grad


def test_trajectories_without_subgoal_rooms_are_one_clear_error(tmp_path):
    write_synthetic(tmp_path, num_trajectories=1, frames=4, size=64)
    with pytest.raises(DatasetError, match="no per-frame subgoal_rooms"):
        SFTTask(_config(tmp_path, weight=1.0))
    config = _config(tmp_path, weight=1.0)
    config.subgoal_target = "turns"
    with pytest.raises(DatasetError, match="no per-frame route_turns.*relabel-stop"):
        SFTTask(config)
    config.subgoal_target = "doors"
    with pytest.raises(ConfigError, match="subgoal_target must be one of"):
        SFTTask(config)


def test_a_turns_head_trains_on_route_turns_and_is_saved_with_its_target(data, tmp_path):
    config = _config(data, weight=1.0)
    config.subgoal_target = "turns"
    task = SFTTask(config)
    assert (task.policy.config.subgoal_classes, task.policy.config.subgoal_target) == (24, "turns")
    example = task.samples.example(0, 0)
    assert example["subgoals"] == [5, -100, 23]  # route_turns of frames 0..2, -1 = no target
    task.policy.save_pretrained(tmp_path / "turns")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "turns")
    assert (loaded.config.subgoal_classes, loaded.config.subgoal_target) == (24, "turns")
    result = held_out_validator(data, max_samples=6, batch=3)(loaded)  # scored on its own target:
    assert result["val_subgoal_majority"] == pytest.approx(2 / 3)  # 5, 23, 5 per trajectory (the rooms: 1/5)


def _head_task(data, target: str, classes: int, first_window: list[int]) -> SFTTask:
    """An SFT task whose sub-goal head predicts `target` (`classes` classes): the first window's
    targets are `first_window`, and the head's cross-entropy enters the loss."""
    config = _config(data, weight=1.0)
    config.subgoal_target = target
    task = SFTTask(config)
    assert (task.policy.config.subgoal_classes, task.policy.config.subgoal_target) == (classes, target)
    assert task.samples.example(0, 0)["subgoals"] == first_window
    batch = task.policy.make_batch([task.samples.example(0, 0)])
    loss = task.policy({**batch, "subgoal_weight": 1.0}) - task.policy({**batch, "subgoal_weight": 0.0})
    assert float(loss) > 0
    return task


def test_a_distance_head_trains_on_the_goal_distance_bins(data):
    task = _head_task(data, "distance", 12, [11, 8, 5])
    result = held_out_validator(data, max_samples=6, batch=3)(task.policy)
    assert result["val_subgoal_near_share"] == pytest.approx(3 / 5)  # bins 11, 8, 5, 2, 0 per trajectory
    assert 0 <= result["val_subgoal_near_auc"] <= 1


def test_a_door_next_head_trains_on_whether_the_doorway_in_view_is_the_routes(data):
    task = _head_task(data, "door_next", 3, [0, 1, 2])
    result = held_out_validator(data, max_samples=6, batch=3)(task.policy)
    assert 0 <= result["val_subgoal_door_auc"] <= 1


def test_a_goal_view_head_trains_on_whether_the_frame_sees_the_goal_landmark(data, tmp_path):
    task = _head_task(data, "goal_view", 2, [0, 0, 1])
    task.policy.save_pretrained(tmp_path / "view")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "view")
    assert (loaded.config.subgoal_classes, loaded.config.subgoal_target) == (2, "goal_view")
    assert held_out_validator(data, max_samples=6, batch=3)(loaded)["val_subgoal_majority"] == pytest.approx(3 / 5)


@pytest.fixture(scope="module")
def worded(tmp_path_factory, data):
    """The sub-goal data with instructions that name every room type by each of its names."""
    from adageovln.envs.world.instructions import ROOM_NAMES

    root = tmp_path_factory.mktemp("worded")
    entries = json.loads((data / "annotations.json").read_text())
    names = [n for room in ROOM_TYPES for n in ROOM_NAMES[room]]
    for k, e in enumerate(entries):
        e["instructions"] = [f"walk from the {names[(k + i) % len(names)]} into the {names[(k + i + 5) % len(names)]}"
                             for i in range(0, len(names), 2)]
    (root / "annotations.json").write_text(json.dumps(entries))
    (root / "images").symlink_to(data / "images")
    return root


def test_the_room_words_head_scores_rooms_with_the_language_heads_name_logits(worded, tmp_path):
    from adageovln.policy.room_words import room_word_tokens

    config = _config(worded, weight=1.0)
    config.subgoal_target = "room_words"
    task = SFTTask(config)
    policy = task.policy
    assert (policy.config.subgoal_classes, policy.config.subgoal_target) == (len(ROOM_TYPES), "room_words")
    assert not list(policy.subgoal_head.parameters())  # nothing of its own: the tied embedding rows
    assert policy.config.subgoal_words[ROOM_TYPES.index("hallway")] == ["hallway", "corridor", "hall"]
    groups = room_word_tokens(policy.processor.tokenizer, policy.config.subgoal_words)
    assert len(groups[ROOM_TYPES.index("hallway")]) == 3 and len(groups[ROOM_TYPES.index("bedroom")]) == 1
    state = torch.randn(5, policy.config.fusion_config.hidden_size)
    logits = policy.vlm.lm_head(state)
    expected = torch.stack([torch.logsumexp(logits[:, g], dim=1) for g in groups], dim=1)
    assert torch.allclose(policy.subgoal_head(state), expected, atol=1e-5)
    # its loss trains the room names' embeddings (tied to the head's rows), and nothing else is saved
    batch = policy.make_batch([task.samples.example(0, 0)])
    policy.train()
    (policy({**batch, "subgoal_weight": 1.0}) - policy({**batch, "subgoal_weight": 0.0})).backward()
    embedding = policy.vlm.get_input_embeddings().weight
    assert embedding.grad[[t for g in groups for t in g]].abs().sum() > 0
    policy.save_pretrained(tmp_path / "p")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "p")
    assert loaded.config.subgoal_target == "room_words"
    with torch.no_grad():
        assert torch.allclose(loaded.subgoal_head(state), policy.subgoal_head(state), atol=1e-6)
