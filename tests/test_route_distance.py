"""The route-distance model: its fit, its file, the agent's odometry, and the rule that STOPs at
the predicted distance.

The rule's scoring from a never-stopping walk is checked against real runs in test_stop_rules.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from adageovln.constants import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT
from adageovln.errors import DatasetError
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.policy.odometry import DeadReckoning, MeasuredOdometry, record_odometry
from adageovln.policy.route_distance import RouteDistanceModel, route_length_m, start_goal_m, words
from adageovln.training.route_distance_fit import fit_from_episodes, held_out_report


def _rooms_corpus(n=200, seed=0):
    """Instructions naming 1-4 rooms, each room 3 m of route (+ noise), with filler words."""
    rng = np.random.default_rng(seed)
    texts, lengths = [], []
    for _ in range(n):
        rooms = int(rng.integers(1, 5))
        filler = " ".join(rng.choice(["then", "walk", "go", "slowly"], size=int(rng.integers(0, 4))))
        texts.append(" ".join(["Enter the room."] * rooms) + " " + filler)
        lengths.append(3.0 * rooms * float(np.exp(rng.normal(0, 0.05))))
    return texts, lengths


def test_words_are_lower_case_letters_and_the_two_marks():
    assert words("Walk out of the Bedroom, then stop.") == ["walk", "out", "of", "the", "bedroom", ",", "then", "stop", "."]


def test_route_length_is_the_sum_of_the_straight_segments():
    assert route_length_m([[0, 0, 0], [3, 0, 4], [3, 0, 10]]) == pytest.approx(11.0)
    assert route_length_m([[1, 2, 3]]) == 0.0


def test_the_fit_learns_that_more_rooms_mean_a_longer_route():
    texts, lengths = _rooms_corpus()
    model = RouteDistanceModel.fit(texts, lengths, ridge=1.0)
    predicted = [model.predict(" ".join(["Enter the room."] * k)) for k in (1, 2, 3, 4)]
    assert predicted == sorted(predicted)
    # log-linear in the word counts: close to 3 m per room where the corpus has most of its mass
    assert predicted[1] == pytest.approx(6.0, rel=0.25) and predicted[2] == pytest.approx(9.0, rel=0.25)
    assert model.report["episodes"] == 200 and model.report["words"] == len({w for t in texts for w in words(t)})
    assert model.report["geometric_mean_m"] == pytest.approx(math.exp(np.mean(np.log(lengths))))
    # a word never seen counts nothing
    assert model.predict("Enter the room. zebra") == pytest.approx(model.predict("Enter the room."))


def test_a_heavier_ridge_pulls_the_prediction_to_the_mean():
    texts, lengths = _rooms_corpus()
    light, heavy = (RouteDistanceModel.fit(texts, lengths, ridge=r) for r in (0.1, 1e6))
    mean = light.report["geometric_mean_m"]
    for k in (1, 4):
        text = " ".join(["Enter the room."] * k)
        assert abs(math.log(heavy.predict(text) / mean)) < abs(math.log(light.predict(text) / mean))


def test_the_model_file_round_trips_and_a_bad_file_is_one_clear_error(tmp_path):
    texts, lengths = _rooms_corpus(50)
    model = RouteDistanceModel.fit(texts, lengths)
    model.save(tmp_path / "m.json")
    again = RouteDistanceModel.load(tmp_path / "m.json")
    assert [again.predict(t) for t in texts] == pytest.approx([model.predict(t) for t in texts], rel=1e-12)
    (tmp_path / "other.json").write_text(json.dumps({"bias": 1.0}))
    with pytest.raises(DatasetError, match="not a route-distance model.*fit-route-distance"):
        RouteDistanceModel.load(tmp_path / "other.json")
    with pytest.raises(DatasetError, match="not a readable route-distance model"):
        RouteDistanceModel.load(tmp_path / "missing.json")


def test_bad_fitting_input_is_one_clear_error():
    with pytest.raises(ValueError, match="as many distances as instructions"):
        RouteDistanceModel.fit(["a", "b"], [1.0])
    with pytest.raises(ValueError, match="target must be one of"):
        RouteDistanceModel.fit(["a", "b"], [1.0, 2.0], target="steps")
    with pytest.raises(ValueError, match="positive number of metres"):
        RouteDistanceModel.fit(["a", "b"], [1.0, 0.0])
    with pytest.raises(ValueError, match="ridge must be > 0"):
        RouteDistanceModel.fit(["a", "b"], [1.0, 2.0], ridge=0)


def test_fit_and_held_out_report_read_a_built_world(tiny_world):
    from adageovln.data.episodes import load_episodes

    episodes = load_episodes(tiny_world, "r2r", "val_unseen")
    for target, truth in (("path_length", lambda e: route_length_m(e.reference_path)), ("displacement", start_goal_m)):
        model = fit_from_episodes([tiny_world], "r2r", "val_unseen", target)
        assert model.report["episodes"] == 3 and model.report["split"] == "val_unseen" and model.target == target
        true = [truth(e) for e in episodes]
        report = held_out_report(model, [tiny_world], "r2r", "val_unseen")
        predicted = [model.predict(e.instruction_text) for e in episodes]
        assert report["episodes"] == 3
        assert report["mean_abs_log_ratio"] == pytest.approx(np.mean(np.abs(np.log(np.divide(predicted, true)))))
    assert [start_goal_m(e) for e in episodes] == pytest.approx(
        [math.dist(e.start_position, e.goal_position) for e in episodes])
    with pytest.raises(DatasetError, match="holds 0 episodes"):
        fit_from_episodes([tiny_world], "r2r", "train")


def test_dead_reckoning_integrates_the_actions_and_skips_blocked_moves():
    odometry = DeadReckoning()
    for action in [MOVE_FORWARD] * 4:
        odometry.step(action)
    for _ in range(6):  # 90 degrees to the left
        odometry.step(TURN_LEFT)
    for action in [MOVE_FORWARD] * 3:
        odometry.step(action)
    odometry.step(MOVE_FORWARD, moved=False)
    assert odometry.path_m == pytest.approx(1.75) and odometry.forward_moves == 8
    assert odometry.displacement_m == pytest.approx(math.hypot(1.0, 0.75))
    # the world's heading convention: forward along -z, a left turn turns towards -x
    assert (odometry.x, odometry.z) == pytest.approx((-0.75, -1.0))
    for _ in range(12):
        odometry.step(TURN_RIGHT)
    assert odometry.heading == pytest.approx(-math.pi / 2)
    # a record: the forward move that left the position unchanged was blocked
    positions = [[0, 0, 0], [0, 0, -0.25], [0, 0, -0.25], [0, 0, -0.25], [0, 0, -0.5]]
    assert record_odometry([MOVE_FORWARD, MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD], positions) == pytest.approx(
        [(0, 0), (0.25, 0.25), (0.25, 0.25), (0.25, 0.25),
         (0.5, math.hypot(0.25 * math.sin(math.radians(15)), 0.25 + 0.25 * math.cos(math.radians(15))))])
    with pytest.raises(ValueError, match="needs one more"):
        record_odometry([MOVE_FORWARD], positions)


def test_dead_reckoning_matches_the_world_s_own_moves(tiny_world):
    from adageovln.data.episodes import load_episodes
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.evaluation.world_data import locate_split

    split = locate_split(tiny_world, "r2r", "val_unseen")
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=split.scenes_dir)
    episode = load_episodes(tiny_world, "r2r", "val_unseen")[0]
    env.reset(episode)
    start = np.array(env.position)
    odometry = DeadReckoning()
    rng = np.random.default_rng(0)
    exact = 0
    for action in rng.choice([MOVE_FORWARD, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT], size=40):
        before = np.array(env.position)
        env.step(int(action))
        odometry.step(int(action), moved=bool(np.any(np.array(env.position) != before)))
        if env.collisions == 0:  # no wall touched yet (no block, no slide): dead reckoning is exact
            assert odometry.displacement_m == pytest.approx(float(np.linalg.norm(np.array(env.position) - start)))
            exact += 1
    assert exact >= 5 and odometry.path_m > 0
    env.close()


def _constant_model(distance_m: float, target: str = "path_length") -> RouteDistanceModel:
    return RouteDistanceModel({}, math.log(distance_m), target, {"geometric_mean_m": distance_m})


def _forward_policy():
    """The tiny policy answering MOVE_FORWARD at every call."""
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    bias = torch.zeros(policy.vlm.get_output_embeddings().out_features)
    bias[policy.processor.action_pieces(0)[1][0]] = 100.0
    policy.vlm.get_output_embeddings().register_forward_hook(lambda module, inputs, output: output + bias.to(output.dtype))
    return policy


def test_the_agent_stops_once_its_odometry_reaches_the_predicted_distance():
    policy = _forward_policy()
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8) for _ in range(6)]
    for target in ("path_length", "displacement"):  # straight ahead the two are the same
        # 0.9 m × factor 1.1 = 0.99 m: four forward moves (1.0 m) reach it, so the fifth call STOPs
        agent = Agent(policy, "full", route_distance=_constant_model(0.9, target), route_distance_factor=1.1)
        agent.reset("walk ahead", {"episode_id": "0"})
        assert agent.route_budget_m == pytest.approx(0.99)
        assert [agent.act(f)[0] for f in frames] == [1, 1, 1, 1, 0, 0]
        assert agent.odometry.path_m == pytest.approx(1.0)
    # a frame that does not change after a forward move: the move was blocked, the odometry stands
    blocked = Agent(policy, "full", route_distance=_constant_model(0.5))
    blocked.reset("walk ahead", {})
    # frames 2 and 3 repeat frame 1 (two blocked moves); frame 4 is new, so 0.5 m are reached there
    assert [blocked.act(f)[0] for f in [frames[0], frames[1], frames[1], frames[1], frames[2], frames[3]]] == \
        [1, 1, 1, 1, 0, 0]
    assert blocked.odometry.forward_moves == 4 and blocked.odometry.path_m == pytest.approx(0.5)
    plain = Agent(policy, "full")
    plain.reset("walk ahead", {})
    assert plain.route_budget_m is None and [plain.act(f)[0] for f in frames] == [1] * 6
    with pytest.raises(ValueError, match="route_distance_factor must be a positive number"):
        Agent(policy, "full", route_distance=_constant_model(1.0), route_distance_factor=0.0)


def test_measured_odometry_sums_the_moves_and_tells_a_blocked_forward_move():
    odometry = MeasuredOdometry([1.0, 0.5, 2.0])
    assert not odometry.step(MOVE_FORWARD, [1.0, 0.5, 1.75])  # a full step
    assert not odometry.step(TURN_LEFT, [1.0, 0.5, 1.75])  # a turn in place is not blocked
    assert odometry.step(MOVE_FORWARD, [1.0, 0.5, 1.74])  # 1 cm: less than a fifth of a step
    assert not odometry.step(MOVE_FORWARD, [0.9, 0.5, 1.66])  # slid along a wall, but moved
    assert not odometry.step(None, [0.9, 0.5, 1.66])  # a frame no action of the agent's preceded
    assert odometry.forward_moves == 3
    assert odometry.path_m == pytest.approx(0.25 + 0.01 + math.hypot(0.1, 0.08))
    assert odometry.displacement_m == pytest.approx(math.hypot(0.1, 0.34))
    for bad in ([0.0, 1.0], [0.0, math.nan, 1.0], "here"):
        with pytest.raises(ValueError, match="three finite numbers"):
            odometry.step(MOVE_FORWARD, bad)


def test_the_agent_reads_measured_positions_for_its_odometry_and_blocked_moves():
    policy = _forward_policy()
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8) for _ in range(6)]  # never equal
    # the robot moved 0.25 m after the first two forward answers, then not at all (a wall)
    positions = [[0.0, 0.0, 0.0], [0.0, 0.0, -0.25], [0.0, 0.0, -0.5], [0.0, 0.0, -0.5], [0.01, 0.0, -0.5],
                 [0.01, 0.0, -0.5]]
    rules = {"route_distance": _constant_model(0.6), "turn_when_blocked": True, "stop_threshold": math.inf}
    agent = Agent(policy, "full", **rules)
    agent.reset("walk ahead", {})
    answers = [agent.act(f, position=p)[0] for f, p in zip(frames, positions, strict=True)]
    # the fourth and sixth calls follow a forward move that did not move: MOVE_FORWARD is ruled out
    # there; the fifth follows a turn (1 cm of drift), so it may go forward again
    assert answers[:3] == [1, 1, 1] and answers[4] == 1 and {answers[3], answers[5]} <= {TURN_LEFT, TURN_RIGHT}
    assert agent.blocked_calls == 2 and agent.odometry.path_m == pytest.approx(0.51)
    assert agent.route_budget_m == pytest.approx(0.6)  # 0.51 m measured < 0.6 m: no STOP
    # the same frames without positions: never equal, so never blocked, and dead reckoning counts 0.25 m a move
    reckoned = Agent(policy, "full", **rules)
    reckoned.reset("walk ahead", {})
    assert [reckoned.act(f)[0] for f in frames] == [1, 1, 1, 0, 0, 0]
    mixed = Agent(policy, "full")
    mixed.reset("walk ahead", {})
    mixed.act(frames[0], position=positions[0])
    with pytest.raises(ValueError, match="first frame came with a position"):
        mixed.act(frames[1])
    mixed.reset("walk ahead", {})
    mixed.act(frames[0])
    with pytest.raises(ValueError, match="first frame came without one"):
        mixed.act(frames[1], position=positions[1])


def test_fit_route_distance_command_writes_a_model_eval_reads_as_an_absolute_path(tiny_world, tmp_path, capsys,
                                                                                  monkeypatch):
    from adageovln.cli import build_parser, main
    from adageovln.cli.evaluation import config_from_args

    out = tmp_path / "distance.json"
    assert main(["fit-route-distance", "--episodes", str(tiny_world), "--split", "val_unseen", "--val-episodes",
                 str(tiny_world), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    model = RouteDistanceModel.load(out)
    assert "displacement: fitted on 3 r2r val_unseen episodes" in printed and "held out (3 r2r val_unseen" in printed
    assert model.target == "displacement" and model.report["held_out"]["episodes"] == 3
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["eval", "--stop-at-route-distance", "distance.json", "--route-distance-factor",
                                      "1.2", "--out", "run"])
    config, _ = config_from_args(args)
    assert config.route_distance_model == str(out.resolve()) and config.route_distance_factor == 1.2
    assert main(["fit-route-distance", "--episodes", str(tiny_world), "--out", str(tmp_path / "x.json")]) == 2
    assert "holds 0 episodes" in capsys.readouterr().err
