"""The route-length model: its fit, its file, and the rule that STOPs at the predicted length.

The rule's scoring from a never-stopping walk is checked against real runs in test_stop_rules.py.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from adageovln.errors import DatasetError
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.policy.route_length import (
    RouteLengthModel,
    fit_from_episodes,
    held_out_report,
    route_length_m,
    words,
)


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
    model = RouteLengthModel.fit(texts, lengths, ridge=1.0)
    predicted = [model.predict(" ".join(["Enter the room."] * k)) for k in (1, 2, 3, 4)]
    assert predicted == sorted(predicted)
    # log-linear in the word counts: close to 3 m per room where the corpus has most of its mass
    assert predicted[1] == pytest.approx(6.0, rel=0.25) and predicted[2] == pytest.approx(9.0, rel=0.25)
    assert model.report["episodes"] == 200 and model.report["words"] == len({w for t in texts for w in words(t)})
    assert model.report["geometric_mean_length_m"] == pytest.approx(math.exp(np.mean(np.log(lengths))))
    # a word never seen counts nothing
    assert model.predict("Enter the room. zebra") == pytest.approx(model.predict("Enter the room."))


def test_a_heavier_ridge_pulls_the_prediction_to_the_mean():
    texts, lengths = _rooms_corpus()
    light, heavy = RouteLengthModel.fit(texts, lengths, 0.1), RouteLengthModel.fit(texts, lengths, 1e6)
    mean = light.report["geometric_mean_length_m"]
    for k in (1, 4):
        text = " ".join(["Enter the room."] * k)
        assert abs(math.log(heavy.predict(text) / mean)) < abs(math.log(light.predict(text) / mean))


def test_the_model_file_round_trips_and_a_bad_file_is_one_clear_error(tmp_path):
    texts, lengths = _rooms_corpus(50)
    model = RouteLengthModel.fit(texts, lengths)
    model.save(tmp_path / "m.json")
    again = RouteLengthModel.load(tmp_path / "m.json")
    assert [again.predict(t) for t in texts] == pytest.approx([model.predict(t) for t in texts], rel=1e-12)
    (tmp_path / "other.json").write_text(json.dumps({"bias": 1.0}))
    with pytest.raises(DatasetError, match="not a route-length model.*fit-route-length"):
        RouteLengthModel.load(tmp_path / "other.json")
    with pytest.raises(DatasetError, match="not a readable route-length model"):
        RouteLengthModel.load(tmp_path / "missing.json")


def test_bad_fitting_input_is_one_clear_error():
    with pytest.raises(ValueError, match="as many lengths as instructions"):
        RouteLengthModel.fit(["a", "b"], [1.0])
    with pytest.raises(ValueError, match="positive number of metres"):
        RouteLengthModel.fit(["a", "b"], [1.0, 0.0])
    with pytest.raises(ValueError, match="ridge must be > 0"):
        RouteLengthModel.fit(["a", "b"], [1.0, 2.0], ridge=0)


def test_fit_and_held_out_report_read_a_built_world(tiny_world):
    model = fit_from_episodes([tiny_world], "r2r", "val_unseen")
    assert model.report["episodes"] == 3 and model.report["split"] == "val_unseen"
    from adageovln.data.episodes import load_episodes

    episodes = load_episodes(tiny_world, "r2r", "val_unseen")
    true = [route_length_m(e.reference_path) for e in episodes]
    report = held_out_report(model, [tiny_world], "r2r", "val_unseen")
    predicted = [model.predict(e.instruction_text) for e in episodes]
    assert report["episodes"] == 3
    assert report["mean_abs_log_ratio"] == pytest.approx(np.mean(np.abs(np.log(np.divide(predicted, true)))))
    with pytest.raises(DatasetError, match="holds 0 episodes"):
        fit_from_episodes([tiny_world], "r2r", "train")


def _constant_model(length_m: float) -> RouteLengthModel:
    return RouteLengthModel({}, math.log(length_m), {"geometric_mean_length_m": length_m})


def test_the_agent_stops_once_its_odometry_reaches_the_predicted_length():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    bias = torch.zeros(policy.vlm.get_output_embeddings().out_features)
    forward = policy.processor.action_pieces(0)[1][0]
    bias[forward] = 100.0  # MOVE_FORWARD at every call
    policy.vlm.get_output_embeddings().register_forward_hook(lambda module, inputs, output: output + bias.to(output.dtype))
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8) for _ in range(6)]
    # 0.9 m × factor 1.1 = 0.99 m: four forward moves (1.0 m) reach it, so the fifth call STOPs
    agent = Agent(policy, "full", route_length=_constant_model(0.9), route_length_factor=1.1)
    agent.reset("walk ahead", {"episode_id": "0"})
    assert agent.route_budget_m == pytest.approx(0.99)
    assert [agent.act(f)[0] for f in frames] == [1, 1, 1, 1, 0, 0]
    plain = Agent(policy, "full")
    plain.reset("walk ahead", {})
    assert plain.route_budget_m is None and [plain.act(f)[0] for f in frames] == [1] * 6
    with pytest.raises(ValueError, match="route_length_factor must be a positive number"):
        Agent(policy, "full", route_length=_constant_model(1.0), route_length_factor=0.0)


def test_fit_route_length_command_writes_a_model_eval_reads_as_an_absolute_path(tiny_world, tmp_path, capsys,
                                                                              monkeypatch):
    from adageovln.cli import build_parser, main
    from adageovln.cli.evaluation import config_from_args

    out = tmp_path / "length.json"
    assert main(["fit-route-length", "--episodes", str(tiny_world), "--split", "val_unseen", "--val-episodes",
                 str(tiny_world), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    model = RouteLengthModel.load(out)
    assert "fitted on 3 r2r val_unseen episodes" in printed and "held out (3 r2r val_unseen" in printed
    assert model.report["held_out"]["episodes"] == 3
    monkeypatch.chdir(tmp_path)
    args = build_parser().parse_args(["eval", "--stop-at-route-length", "length.json", "--route-length-factor", "1.2",
                                      "--out", "run"])
    config, _ = config_from_args(args)
    assert config.route_length_model == str(out.resolve()) and config.route_length_factor == 1.2
    assert main(["fit-route-length", "--episodes", str(tiny_world), "--out", str(tmp_path / "x.json")]) == 2
    assert "holds 0 episodes" in capsys.readouterr().err
