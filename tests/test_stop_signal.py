"""How well per-call signals rank the goal on a run's own walk (`evaluation.stop_signal`)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from eval_support import eval_config

from adageovln.constants import SUCCESS_DISTANCE
from adageovln.envs.world.goal_view import GoalView
from adageovln.envs.world.house import House, Room, WorldObject
from adageovln.evaluation.runner import Shard, run_eval
from adageovln.evaluation.stop_signal import call_facts, call_signals, rank_auc, signal_aucs

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_rank_auc_is_the_share_of_positive_negative_pairs_ranked_right_ties_counting_half():
    positive = torch.tensor([False, False, True, True])
    assert rank_auc(torch.tensor([0.0, 1.0, 2.0, 3.0]), positive) == 1.0
    assert rank_auc(torch.tensor([3.0, 2.0, 1.0, 0.0]), positive) == 0.0
    assert rank_auc(torch.tensor([3.0, 1.0, 2.0, 0.0]), torch.tensor([False, True, True, False])) == 0.5
    assert rank_auc(torch.ones(4), positive) == 0.5  # all tied: no information
    assert rank_auc(torch.tensor([0.0, 1.0, 1.0, 2.0]), positive) == pytest.approx(7 / 8)  # one tied pair of four
    assert rank_auc(torch.tensor([0.0, 1.0]), torch.tensor([True, True])) is None


def _house():
    room = Room(0, "kitchen", (0.0, 0.0, 6.0, 4.0), "plain", (0.5, 0.5, 0.5), "plain", (0.8, 0.8, 0.8))
    plant = WorldObject("plant", "green", 0, (0.7, 1.7, 1.3, 2.3), [], collider=False)
    return House("h", 6.0, 4.0, 2.5, [room], [], [], [plant])


def _record():
    """Four calls walking along +x at z = 2, facing -x (towards the plant at x = 1) at calls 0 and 3."""
    positions = [[x, 0.0, 2.0] for x in (5.0, 4.0, 3.0, 2.0, 2.0)]
    return {"agent_call_steps": [0, 1, 2, 3], "positions": positions,
            "headings": [math.pi / 2, -math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2],
            "distance_to_goal": [4.0, 3.0, 2.0, 1.0, 1.0], "p_stop": [0.1, 0.2, 0.3, 0.4],
            "subgoal_target": "goal_view", "subgoal_probs": [[0.9, 0.1], [0.6, 0.4], [0.7, 0.3], [0.2, 0.8]]}


def test_the_facts_of_each_call_are_the_success_radius_and_the_landmark_in_view():
    view = GoalView(_house(), (1.2, 0.0, 2.0))
    assert view.landmark is not None
    facts = call_facts(_record(), view, 3.0, 90.0)
    assert facts["within_radius"] == [d < SUCCESS_DISTANCE for d in (4.0, 3.0, 2.0, 1.0)]
    assert facts["sees_goal"] == [False, False, False, True]  # 4 m away facing it; then facing away; then 1 m, facing
    assert call_signals(_record()) == {"p_stop": [0.1, 0.2, 0.3, 0.4], "p_goal_view": [0.1, 0.4, 0.3, 0.8]}
    result = signal_aucs([_record()], [view], 3.0, 90.0)
    assert result["calls"] == 4 and result["positives"] == {"within_radius": 2, "sees_goal": 1}
    assert result["auc"]["p_stop"] == {"within_radius": 1.0, "sees_goal": 1.0}
    assert result["auc"]["p_goal_view"]["within_radius"] == pytest.approx(3 / 4)
    plain = {k: v for k, v in _record().items() if not k.startswith("subgoal")}
    assert set(signal_aucs([_record(), plain], [view, view], 3.0, 90.0)["auc"]) == {"p_stop"}  # only the shared one
    with pytest.raises(ValueError, match="one GoalView per record"):
        signal_aucs([_record()], [], 3.0, 90.0)
    # a goal-distance head's P(within 3 m): its six bins under the success radius, summed
    distance = {**_record(), "subgoal_target": "distance",
                "subgoal_probs": [[0.0] * 6 + [1.0] + [0.0] * 5, [0.1] * 6 + [0.4] + [0.0] * 5,
                                  [0.05] * 12, [0.5] + [0.0] * 10 + [0.5]]}
    assert call_signals(distance)["p_near"] == pytest.approx([0.0, 0.6, 0.3, 0.5])


def test_stop_signal_reads_a_world_run(tiny_checkpoint, tiny_world, tmp_path, capsys):
    from adageovln.cli import main
    from adageovln.evaluation.results import run_records

    out = tmp_path / "run"
    run_eval(eval_config(tiny_checkpoint, tiny_world, out, max_steps=8, stop_threshold=math.inf), shard=Shard(0, 1))
    assert main(["stop-signal", str(out), "--view-m", "50", "--out", str(tmp_path / "s.json")]) == 0
    saved = json.loads((tmp_path / "s.json").read_text())
    assert saved["calls"] == sum(len(r["agent_call_steps"]) for r in run_records(out)) == saved["episodes"] * 8
    assert set(saved["auc"]) == {"p_stop"} and f"{saved['calls']} calls" in capsys.readouterr().out
    assert main(["stop-signal", str(tmp_path / "none")]) == 2
