"""The goal detector: the phrase an instruction stops at, the landmarks a pose sees, the network and
its training, the Agent's STOP rule over it, and the rule scored from a never-stopping walk against
real runs of it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from eval_support import eval_config

from adageovln.constants import STOP
from adageovln.data import load_episodes
from adageovln.envs.world.goal_view import GoalView, landmarks, phrases_in_view
from adageovln.envs.world.scenes import SceneStore
from adageovln.errors import CheckpointError, DatasetError
from adageovln.evaluation.config import EvalConfig
from adageovln.evaluation.detector_rules import (
    cached_probabilities,
    detector_call,
    detector_probabilities,
    score_goal_detector,
)
from adageovln.evaluation.results import run_records
from adageovln.evaluation.runner import Shard, run_eval
from adageovln.evaluation.stop_rules import cut_metrics, never_stopping_records
from adageovln.policy.goal_detector import (
    GoalDetector,
    GoalDetectorConfig,
    GoalDetectorRule,
    first_firing_call,
    goal_scores,
)
from adageovln.policy.route_distance import RouteDistanceModel
from adageovln.training.goal_detector_fit import (
    GoalDetectorFitConfig,
    HouseIndex,
    PhraseFrames,
    fit_goal_detector,
    world_detector_config,
    world_phrases,
)
from adageovln.training.loop import LoopConfig

STEPS = 16
COMPARED = ("success", "oracle_success", "distance_to_goal", "oracle_navigation_error", "spl", "path_length", "steps")
TINY = {"image_size": 32, "widths": (4, 8)}
DETECTOR = GoalDetector(world_detector_config(**TINY))  # its phrases and stop verbs are the world's


def goal_phrase(instruction: str) -> str | None:
    return DETECTOR.goal_phrase(instruction)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_stop_clause_names_the_goal_phrase_the_longest_first():
    assert goal_phrase("Exit the bedroom. Pass the red sofa then stop by the wooden coffee table.") == \
        "wooden coffee table"
    assert goal_phrase("Walk into the kitchen and Stand beside the black fridge in the kitchen.") == "black fridge"
    assert goal_phrase("Go past the green plant and stop in the kitchen.") is None  # a room ending
    assert goal_phrase("Wait near the TV. Then wait near the white bookshelf.") == "white bookshelf"  # the last one
    assert goal_phrase("stop by the purple sofa") is None  # no sofa is purple


def test_the_world_s_instructions_stop_at_the_goal_landmark_s_phrase(tiny_world):
    store = SceneStore(tiny_world / "scenes")
    episodes = load_episodes(tiny_world, "r2r", "val_unseen") + load_episodes(tiny_world, "r2r", "train")
    named = 0
    for e in episodes:
        house = store.house(e.scene_id)
        assert {o.phrase() for o in landmarks(house)} <= set(world_phrases())
        view = GoalView(house, e.goal_position)
        expected = None if view.landmark is None else view.landmark.phrase()
        assert goal_phrase(e.instruction_text) == expected, e.instruction_text
        named += expected is not None
    assert named > 0


def test_a_pose_sees_the_landmarks_of_its_room_in_front_within_the_distance(tiny_world):
    store = SceneStore(tiny_world / "scenes")
    e = load_episodes(tiny_world, "r2r", "val_unseen")[0]
    house = store.house(e.scene_id)
    o = next(o for o in landmarks(house) if house.room_at(*o.center) == o.room)
    cx, cz = o.center
    # 1 m from its centre towards the room's middle, facing it (heading 0 looks along -z)
    x0, z0, x1, z1 = house.rooms[o.room].rect
    d = np.array([(x0 + x1) / 2 - cx, (z0 + z1) / 2 - cz])
    d = d / max(np.linalg.norm(d), 1e-9)
    position = [cx + d[0], 0.0, cz + d[1]]
    facing = math.atan2(d[0], d[1])  # forward (-sin h, -cos h) points back at the landmark
    assert o.phrase() in phrases_in_view(house, position, facing, 1.5, 90.0)
    assert o.phrase() not in phrases_in_view(house, position, facing, 0.5, 90.0)  # too far for 0.5 m
    assert o.phrase() not in phrases_in_view(house, position, facing + math.pi, 1.5, 90.0) or \
        any(p.phrase() == o.phrase() and p is not o for p in landmarks(house))  # behind it (unless a twin)
    with pytest.raises(ValueError, match="max_distance > 0"):
        phrases_in_view(house, position, facing, 0.0, 90.0)


def test_the_detector_saves_loads_and_refuses_bad_input(tmp_path):
    torch.manual_seed(0)
    detector = GoalDetector(world_detector_config(**TINY))
    frames = np.random.default_rng(0).integers(0, 256, size=(3, 40, 50, 3), dtype=np.uint8)
    detector.eval()
    detector.save(tmp_path / "d")
    back = GoalDetector.load(tmp_path / "d")
    with torch.no_grad():
        (phrases, rooms), (phrases_back, rooms_back) = detector(frames), back(frames)
    assert torch.equal(phrases, phrases_back) and torch.equal(rooms, rooms_back)
    assert phrases.shape == (3, len(world_phrases())) and rooms.shape == (3, 7)
    p, room_p = GoalDetectorRule(back).score(frames[0], "red sofa", 2)
    assert 0.0 < p < 1.0 and p == pytest.approx(float(torch.sigmoid(phrases[0, back.index["red sofa"]])))
    assert room_p == pytest.approx(float(torch.softmax(rooms[0], -1)[2]))
    assert GoalDetectorRule(back).score(frames[0], "red sofa", None)[1] is None
    assert back.goal_room("Leave the kitchen, enter the lounge and stop by the red sofa.") == 2  # living room
    with pytest.raises(ValueError, match="knows no phrase 'purple sofa'"):
        back.probabilities(frames[0], "purple sofa")
    with pytest.raises(ValueError, match=r"RGB frames \[B, H, W, 3\]"):
        back(frames[..., :2])
    with pytest.raises(CheckpointError, match="no goal detector.*train-goal-detector"):
        GoalDetector.load(tmp_path / "missing")
    raw = json.loads((tmp_path / "d" / "detector.json").read_text())
    (tmp_path / "d" / "detector.json").write_text(json.dumps({**raw, "image_size": 4}))
    with pytest.raises(CheckpointError, match="not a goal detector.*image_size >= 16"):
        GoalDetector.load(tmp_path / "d")
    with pytest.raises(ValueError, match="verbs of a stop clause"):
        GoalDetectorConfig(phrases=("red sofa",), stop_verbs=())
    with pytest.raises(ValueError, match="distinct phrases"):
        GoalDetectorConfig(phrases=("red sofa", "red sofa"), stop_verbs=("stop by",))
    for bad, match in [({"calls": 0}, "calls >= 1"), ({"threshold": 0.0}, r"threshold must lie in \(0, 1\]")]:
        with pytest.raises(ValueError, match=match):
            GoalDetectorRule(detector, **bad)
    with pytest.raises(ValueError, match="EvalConfig goal_detector_.*calls >= 1"):
        EvalConfig(goal_detector="d", goal_detector_calls=0)


def test_the_rule_fires_at_the_first_run_of_calls_at_the_threshold():
    p = [0.1, 0.6, 0.2, 0.7, 0.8, 0.9]
    assert first_firing_call(p, 0.5, 1) == 1
    assert first_firing_call(p, 0.5, 2) == 4
    assert first_firing_call(p, 0.5, 3) == 5
    assert first_firing_call(p, 0.95, 1) is None
    rule = GoalDetectorRule(DETECTOR, threshold=0.5, calls=2)
    none = [None] * len(p)
    assert [rule.fires(p[: i + 1], none[: i + 1]) for i in range(len(p))] == [False, False, False, False, True, True]
    rooms = [1.0, 1.0, 1.0, 0.5, 1.0, 1.0]  # the room factor halves call 3's score
    assert [rule.fires(p[: i + 1], rooms[: i + 1]) for i in range(len(p))] == [False] * 5 + [True]
    alone = GoalDetectorRule(DETECTOR, threshold=0.5, calls=2, with_room=False)
    assert [alone.fires(p[: i + 1], rooms[: i + 1]) for i in range(len(p))] == [False] * 4 + [True, True]


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    from adageovln.envs.world.views import write_views

    out = tmp_path_factory.mktemp("views") / "views"
    write_views(out, houses=2, per_house=12, progress=False)
    return out


def test_training_fits_the_phrases_of_its_frames_and_validates(views, tmp_path):
    config = GoalDetectorFitConfig(data=[str(views / "frames")], world=[str(views)], val_data=[str(views / "frames")],
                                   detector=world_detector_config(view_m=3.0, **TINY), val_frames=24,
                                   loop=LoopConfig(max_steps=60, global_batch=8, save_every=30, log_every=10))
    config.optim.lr = 1e-2
    frames = PhraseFrames(config.data, HouseIndex(config.world), config.detector)
    assert len(frames) == 24 and frames.labels.sum() > 0  # half the views are aimed at a landmark
    assert (frames.rooms >= 0).sum() > 12 and frames.rooms.max() < 7
    task, _result = fit_goal_detector(config, tmp_path / "run", log=lambda _m: None)
    summary = json.loads((tmp_path / "run" / "final" / "training_summary.json").read_text())
    v = summary["validation"]
    assert v["val_pairs"] > v["val_positives"] > 0 and v["val_auc"] > 0.8  # it fits the frames it saw
    logged = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    room_ce = [row["room_ce"] for row in logged if "room_ce" in row]
    assert len(room_ce) == 60 and np.mean(room_ce[-10:]) < 0.75 * np.mean(room_ce[:10])  # the room head learns too
    assert 0.0 <= v["val_room_accuracy"] <= 1.0
    trained = GoalDetector.load(tmp_path / "run" / "final")
    with torch.no_grad():
        assert torch.equal(trained(frames.frames([0, 1]))[0], task.model.eval()(frames.frames([0, 1]))[0])
    (tmp_path / "empty" / "scenes").mkdir(parents=True)
    with pytest.raises(DatasetError, match="is in 0 of the worlds"):
        PhraseFrames(config.data, HouseIndex([str(tmp_path / "empty")]), config.detector)
    with pytest.raises(DatasetError, match="has no scenes/ folder"):
        HouseIndex([str(tmp_path / "run")])


@pytest.fixture(scope="module")
def never_run(tiny_checkpoint, tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("detector_never") / "run"
    run_eval(eval_config(tiny_checkpoint, tiny_world, out, max_steps=STEPS, stop_threshold=math.inf), shard=Shard(0, 1))
    return out


def test_the_rule_cut_from_the_walk_equals_runs_of_that_rule(never_run, tiny_checkpoint, tiny_world, tmp_path):
    torch.manual_seed(1)
    GoalDetector(world_detector_config(**TINY)).save(tmp_path / "detector")
    records = never_stopping_records(never_run)
    probabilities = cached_probabilities(never_run, records, tmp_path / "detector", tmp_path / "p.json")
    assert cached_probabilities(never_run, records, tmp_path / "detector", tmp_path / "p.json") == probabilities
    assert any(p is not None for p in probabilities)
    fired = 0
    for with_room in (True, False):
        scores = sorted(v for p in probabilities if p is not None for v in goal_scores(p["phrase"], p["room"], with_room))
        threshold = scores[len(scores) // 2]  # the detector passes it at some calls and not at others
        for calls in (1, 2):
            out = tmp_path / f"rule{calls}{with_room}"
            run_eval(eval_config(tiny_checkpoint, tiny_world, out, max_steps=STEPS, stop_threshold=math.inf,
                                 goal_detector=str(tmp_path / "detector"), goal_detector_threshold=threshold,
                                 goal_detector_calls=calls, goal_detector_room=with_room), shard=Shard(0, 1))
            real = {r["episode_id"]: r for r in run_records(out)}
            row = score_goal_detector(records, probabilities, (threshold,), (calls,), (with_room,))[0]
            for r, p in zip(records, probabilities, strict=True):
                measured = real[r["episode_id"]]
                assert measured["goal_phrase"] == goal_phrase(r["instruction"])
                call = detector_call(p, threshold, calls, with_room)
                cut = cut_metrics(r, call)
                assert {k: cut[k] for k in COMPARED} == pytest.approx({k: measured["metrics"][k] for k in COMPARED})
                if p is not None:  # the frames rendered again give the probabilities the run saw
                    n = len(measured["goal_detector_p"])
                    assert measured["goal_detector_p"] == pytest.approx(p["phrase"][:n], abs=1e-5)
                    assert measured["goal_detector_room_p"] == pytest.approx(p["room"][:n], abs=1e-5)
                    assert measured["goal_detector_room"] == DETECTOR.goal_room(r["instruction"])
                if call is not None:
                    step = r["agent_call_steps"][call]
                    assert measured["actions"] == [*r["actions"][:step], STOP]
                fired += call is not None
            assert row["stopped"] == sum(detector_call(p, threshold, calls, with_room) is not None for p in probabilities)
    assert fired > 0
    again = detector_probabilities(never_run, records, GoalDetector.load(tmp_path / "detector"))
    assert again == probabilities
    # with the route-distance STOP beside it: a far budget changes nothing, a near one stops at the first forward move
    model = RouteDistanceModel({}, math.log(1.0), "path_length", {"geometric_mean_m": 1.0})
    alone = score_goal_detector(records, probabilities, (1.0,), (1,))[0]
    far = score_goal_detector(records, probabilities, (1.0,), (1,), (True,), model, 1e6)[0]
    near = score_goal_detector(records, probabilities, (1.0,), (1,), (True,), model, 1e-6)[0]
    assert alone["stopped"] == far["stopped"] == 0 and far["route_factor"] == 1e6
    assert near["stopped"] == sum(any(a == 1 for a in r["actions"]) for r in records) > 0
    model.save(tmp_path / "route.json")
    out = tmp_path / "both"
    run_eval(eval_config(tiny_checkpoint, tiny_world, out, max_steps=STEPS, stop_threshold=math.inf,
                         goal_detector=str(tmp_path / "detector"), goal_detector_threshold=1.0,
                         route_distance_model=str(tmp_path / "route.json"), route_distance_factor=1e-6), shard=Shard(0, 1))
    assert sum(r["stop"] for r in run_records(out)) == near["stopped"]
    with pytest.raises(ValueError, match="route_factor needs a route-distance model"):
        score_goal_detector(records, probabilities, (0.5,), (1,), (True,), None, 2.0)


def test_the_commands_train_a_detector_that_eval_reads_and_stop_rules_scores(views, never_run, tmp_path, capsys):
    from adageovln.cli import main

    assert main(["train-goal-detector", "--data", str(views / "frames"), "--world", str(views), "--out",
                 str(tmp_path / "d"), "--max-steps", "2", "--batch", "4", "--image-size", "32", "--threads", "1"]) == 0
    assert GoalDetector.load(tmp_path / "d" / "final").config.image_size == 32
    assert main(["stop-rules", str(never_run), "--min-forward", "0", "--goal-detector", str(tmp_path / "d" / "final"),
                 "--detector-thresholds", "0.5", "0.9", "--detector-calls", "1", "--out", str(tmp_path / "rows.json")]) == 0
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert [(r.get("detector_threshold"), r.get("detector_calls"), r.get("detector_with_room")) for r in rows[-2:]] == \
        [(0.5, 1, True), (0.9, 1, True)]
    capsys.readouterr()
    assert main(["stop-rules", str(never_run), "--goal-detector", str(tmp_path / "missing")]) == 2
    assert "no goal detector" in capsys.readouterr().err
