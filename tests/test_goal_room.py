"""The goal-room STOP rule: the words that name the goal's room type, the Agent's rule over its
`here` head, and the rule scored from a never-stopping walk against real runs of it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from eval_support import eval_config

from adageovln.constants import STOP
from adageovln.errors import DatasetError
from adageovln.evaluation.config import EvalConfig
from adageovln.evaluation.results import run_records
from adageovln.evaluation.runner import Shard, run_eval
from adageovln.evaluation.stop_rules import (
    cut_metrics,
    goal_room_head_call,
    never_stopping_records,
    score_goal_room_head,
)
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.policy.goal_room import GoalRoomRule, GoalRoomWords
from adageovln.policy.odometry import record_odometry
from adageovln.policy.route_distance import RouteDistanceModel
from adageovln.training.goal_room_fit import goal_room_report, world_goal_room_words

STEPS = 16
COMPARED = ("success", "oracle_success", "distance_to_goal", "oracle_navigation_error", "spl", "path_length", "steps")
ROOMS = GoalRoomWords(["bedroom", "kitchen", "hallway"], {"bedroom": 0, "kitchen": 1, "hall": 2, "hallway": 2,
                                                           "corridor": 2})

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_room_named_last_is_the_goal_s_whatever_the_case_and_the_longest_phrase_wins():
    assert ROOMS.room("Exit the bedroom into the hall. Enter the kitchen and stop.") == 1
    assert ROOMS.room("Leave the KITCHEN, walk down the Hallway") == 2  # "hallway", not "hall" + "way"
    assert ROOMS.room("Walk out of the kitchen into the corridor then into the bedroom.") == 0
    assert ROOMS.room("Walk to the bedrooms' end") is None  # whole words only
    assert ROOMS.room("Turn left and stop by the plant.") is None


def test_bad_words_and_bad_files_are_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match="needs room classes and phrases"):
        GoalRoomWords([], {})
    with pytest.raises(ValueError, match="name a class 0..1"):
        GoalRoomWords(["bedroom", "kitchen"], {"bedroom": 0, "kitchen": 2})
    ROOMS.save(tmp_path / "words.json")
    back = GoalRoomWords.load(tmp_path / "words.json")
    assert (back.classes, back.names) == (ROOMS.classes, ROOMS.names)
    with pytest.raises(DatasetError, match="no goal-room words file.*goal-room-words"):
        GoalRoomWords.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text(json.dumps({"classes": ["a"]}))
    with pytest.raises(DatasetError, match="not a goal-room words file.*goal-room-words"):
        GoalRoomWords.load(tmp_path / "bad.json")
    for bad, match in [({"calls": 0}, "calls >= 1"), ({"threshold": 0.0}, r"threshold must lie in \(0, 1\]"),
                       ({"threshold": 1.5}, "threshold"), ({"after": -0.5}, "after must be a fraction >= 0"),
                       ({"after": math.inf}, "after must be")]:
        with pytest.raises(ValueError, match=match):
            GoalRoomRule(ROOMS, **bad)


def test_the_world_s_instructions_name_the_goal_s_room_last(tiny_world):
    words = world_goal_room_words()
    report = goal_room_report(words, [tiny_world], "r2r", "val_unseen")
    assert report["episodes"] == 3 and report["accuracy"] == 1.0 and report["unnamed"] == 0.0
    assert 0 < report["majority"] <= 1.0


def _here_policy(room: int | None = None):
    """The tiny policy with a `here` head of 3 classes answering MOVE_FORWARD at every call; its
    head gives class `room` a probability near 1 (None: the fresh head's own)."""
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    bias = torch.zeros(policy.vlm.get_output_embeddings().out_features)
    bias[policy.processor.action_pieces(0)[1][0]] = 100.0
    policy.vlm.get_output_embeddings().register_forward_hook(lambda module, inputs, output: output + bias.to(output.dtype))
    policy.add_subgoal_head(3, "here")
    if room is not None:
        with torch.no_grad():
            policy.subgoal_head.weight.zero_()
            policy.subgoal_head.bias.zero_()
            policy.subgoal_head.bias[room] = 20.0
    return policy


def _frames(n: int):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8) for _ in range(n)]


def test_the_agent_stops_after_the_head_named_the_goal_s_room_at_the_last_calls():
    frames = _frames(6)
    agent = Agent(_here_policy(room=1), "full", goal_room=GoalRoomRule(ROOMS, calls=3, threshold=0.9))
    agent.reset("Exit the bedroom and enter the kitchen.", {})
    assert agent.goal_room_class == 1
    assert [agent.act(f)[0] for f in frames] == [1, 1, 0, 0, 0, 0]  # the third call in a row STOPs
    agent.reset("Exit the kitchen and enter the bedroom.", {})  # the head never names the bedroom
    assert agent.goal_room_class == 0 and [agent.act(f)[0] for f in frames] == [1] * 6
    agent.reset("Walk ahead and stop by the plant.", {})  # no room named: the rule is off for the episode
    assert agent.goal_room_class is None and [agent.act(f)[0] for f in frames] == [1] * 6
    # not before the odometry reached half of a 1 m prediction: two forward moves (0.5 m) first
    model = RouteDistanceModel({}, math.log(1.0), "path_length", {"geometric_mean_m": 1.0})
    late = Agent(_here_policy(room=1), "full", route_distance=model, route_distance_factor=100.0,
                 goal_room=GoalRoomRule(ROOMS, calls=1, threshold=0.9, after=0.5))
    late.reset("Enter the kitchen.", {})
    assert late.route_predicted_m == pytest.approx(1.0) and [late.act(f)[0] for f in frames] == [1, 1, 0, 0, 0, 0]


def test_the_agent_refuses_the_rule_without_a_here_head_or_a_route_model_for_after():
    policy = _here_policy()
    policy.add_subgoal_head(4, "rooms", replace=True)
    with pytest.raises(ValueError, match="target 'here', 3 classes.*'rooms' head of 4 classes.*--subgoal-target here"):
        Agent(policy, "full", goal_room=GoalRoomRule(ROOMS))
    with pytest.raises(ValueError, match="after=0.5 is a fraction of the predicted route distance"):
        Agent(_here_policy(), "full", goal_room=GoalRoomRule(ROOMS, after=0.5))
    with pytest.raises(ValueError, match="goal_room_after=0.5.*set route_distance_model"):
        EvalConfig(goal_room_words="words.json", goal_room_after=0.5)
    with pytest.raises(ValueError, match="EvalConfig goal_room_.*calls >= 1"):
        EvalConfig(goal_room_words="words.json", goal_room_calls=0)


@pytest.fixture(scope="module")
def here_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", mapping="hierarchical", fusion={"scale_init": 1.0})
    policy.add_subgoal_head(len(world_goal_room_words().classes), "here")
    folder = tmp_path_factory.mktemp("here") / "ckpt"
    policy.save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def here_never_run(here_checkpoint, tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("here_never") / "run"
    run_eval(eval_config(here_checkpoint, tiny_world, out, max_steps=STEPS, stop_threshold=math.inf), shard=Shard(0, 1))
    return out


def test_the_goal_room_rule_cut_from_the_walk_equals_runs_of_that_rule(here_never_run, here_checkpoint, tiny_world,
                                                                       tmp_path):
    records = never_stopping_records(here_never_run)
    words = world_goal_room_words()
    words.save(tmp_path / "words.json")
    rooms = [words.room(r["instruction"]) for r in records]
    assert all(r["subgoal_target"] == "here" for r in records) and None not in rooms
    p = sorted(probs[room] for r, room in zip(records, rooms, strict=True) for probs in r["subgoal_probs"])
    threshold = p[len(p) // 2]  # the head passes it at some calls and not at others
    fired = 0
    for calls in (1, 2):
        real = {r["episode_id"]: r for r in _run(here_checkpoint, tiny_world, tmp_path / f"room{calls}",
                                                 goal_room_words=str(tmp_path / "words.json"), goal_room_calls=calls,
                                                 goal_room_threshold=threshold)}
        for r, room in zip(records, rooms, strict=True):
            call = goal_room_head_call(r, room, calls, threshold)
            cut, measured = cut_metrics(r, call), real[r["episode_id"]]
            assert {k: cut[k] for k in COMPARED} == pytest.approx({k: measured["metrics"][k] for k in COMPARED})
            assert measured["goal_room_class"] == room
            if call is not None:
                step = r["agent_call_steps"][call]
                assert measured["actions"] == [*r["actions"][:step], STOP]
                assert all(probs[room] >= threshold for probs in r["subgoal_probs"][call - calls + 1: call + 1])
            fired += call is not None
    assert fired > 0
    # after a fraction of a route model's prediction, and with its own STOP beside it
    reached = sorted(record_odometry(r["actions"], r["positions"])[-1][0] for r in records)
    model = RouteDistanceModel({}, math.log(max(reached[-1], 0.25)), "path_length", {"geometric_mean_m": 1.0})
    rows = score_goal_room_head(records, words, (1,), (threshold, 1.0), (0.0, 0.5), model, None)
    assert [(row["threshold"], row["after"]) for row in rows] == [(threshold, 0.0), (threshold, 0.5), (1.0, 0.0),
                                                                   (1.0, 0.5)]
    assert rows[2]["stopped"] == 0 and rows[2]["capped"] == 3  # the head never gives a probability of 1
    far = score_goal_room_head(records, words, (1,), (threshold,), (0.0,), model, 1e6)[0]  # never reached
    assert {k: far[k] for k in ("successes", "stopped", "steps")} == {k: rows[0][k] for k in ("successes", "stopped",
                                                                                              "steps")}
    near = score_goal_room_head(records, words, (1,), (1.0,), (0.0,), model, 1e-6)[0]  # after the first forward move
    moved = sum(any(a == 1 for a in r["actions"]) for r in records)
    assert near["stopped"] == moved > 0 and near["route_factor"] == 1e-6
    with pytest.raises(ValueError, match="needs a route-distance model"):
        score_goal_room_head(records, words, (1,), (0.5,), (0.5,))


def test_a_walk_of_another_head_is_one_clear_error(here_never_run):
    record = dict(never_stopping_records(here_never_run)[0], subgoal_target="door_next")
    with pytest.raises(DatasetError, match="'here' sub-goal head.*'door_next'"):
        goal_room_head_call(record, 0, 1, 0.5)


def _run(checkpoint, world, out, **rule):
    run_eval(eval_config(checkpoint, world, out, max_steps=STEPS, stop_threshold=math.inf, **rule), shard=Shard(0, 1))
    return run_records(out)


def test_the_commands_write_the_words_eval_reads_and_stop_rules_scores(tiny_world, here_never_run, tmp_path, capsys,
                                                                       monkeypatch):
    from adageovln.cli import build_parser, main
    from adageovln.cli.evaluation import config_from_args

    out = tmp_path / "words.json"
    assert main(["goal-room-words", "--episodes", str(tiny_world), "--split", "val_unseen", "--out", str(out)]) == 0
    assert "goal room's type in 100.0% of 3 r2r val_unseen episodes" in capsys.readouterr().out
    assert GoalRoomWords.load(out).report["checked"]["accuracy"] == 1.0
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["eval", "--stop-in-goal-room", "words.json", "--goal-room-calls", "2",
                                      "--goal-room-threshold", "0.3", "--out", "run"])
    config, _ = config_from_args(args)
    assert (config.goal_room_words, config.goal_room_calls, config.goal_room_threshold, config.goal_room_after) == \
        (str(out.resolve()), 2, 0.3, 0.0)
    assert main(["stop-rules", str(here_never_run), "--min-forward", "0", "--goal-room-words", str(out),
                 "--room-calls", "1", "2", "--room-thresholds", "0.2", "--out", str(tmp_path / "rows.json")]) == 0
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert [r["rule"] for r in rows] == ["argmax", "goal room: head >= 0.2 at 1 calls", "goal room: head >= 0.2 at 2 calls"]
    assert main(["goal-room-words", "--episodes", str(tiny_world), "--out", str(tmp_path / "x.json")]) == 2
