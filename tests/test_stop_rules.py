"""STOP rules scored from one never-stopping evaluation equal the evaluations of those rules.

The tiny random policy on the tiny world: `eval --stop-threshold inf` records its walk and per call
P(STOP) and whether STOP won; cutting that walk at a rule's first STOP must give, episode by
episode, exactly the metrics of an evaluation run with the rule (`stop_after_forward`,
`stop_threshold`), and a rule that never fires walks the never-stopping walk itself.
"""

from __future__ import annotations

import math

import pytest
from eval_support import eval_config

from adageovln.constants import MOVE_FORWARD, STOP
from adageovln.errors import DatasetError
from adageovln.evaluation.config import EvalConfig
from adageovln.evaluation.results import run_records
from adageovln.evaluation.runner import Shard, run_eval
from adageovln.evaluation.stop_rules import (
    cut_metrics,
    goal_room_call,
    goal_view_call,
    goal_views,
    markdown,
    never_stopping_records,
    route_distance_call,
    rule_metrics,
    run_houses,
    score_goal_room,
    score_goal_view,
    score_route_distance,
    score_rules,
    stop_call,
)
from adageovln.policy.odometry import record_odometry
from adageovln.policy.route_distance import RouteDistanceModel

STEPS = 16
COMPARED = ("success", "oracle_success", "distance_to_goal", "oracle_navigation_error", "spl", "path_length", "steps")


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # the runner sets one thread; restored after


@pytest.fixture(scope="module")
def never_run(tiny_checkpoint, tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("never") / "run"
    run_eval(eval_config(tiny_checkpoint, tiny_world, out, max_steps=STEPS, stop_threshold=math.inf), shard=Shard(0, 1))
    return out


def _run(tiny_checkpoint, tiny_world, out, **rule):
    run_eval(eval_config(tiny_checkpoint, tiny_world, out, max_steps=STEPS, **rule), shard=Shard(0, 1))
    return {r["episode_id"]: r for r in run_records(out)}


def test_the_never_stopping_run_walks_to_the_limit_and_records_every_call(never_run):
    records = never_stopping_records(never_run)
    assert len(records) == 3
    for r in records:
        assert not r["stop"] and r["steps"] == STEPS and STOP not in r["actions"]
        assert len(r["p_stop"]) == len(r["stop_won"]) == len(r["agent_call_steps"]) == STEPS


def test_rules_cut_from_the_never_stopping_walk_equal_runs_of_those_rules(never_run, tiny_checkpoint, tiny_world,
                                                                           tmp_path):
    records = never_stopping_records(never_run)
    p = sorted(v for r in records for v in r["p_stop"])
    median = p[len(p) // 2]  # fires at some calls and not at others
    forwards = max(sum(a == MOVE_FORWARD for a in r["actions"]) for r in records)
    stopped = 0
    for min_forward, threshold in [(0, None), (0, median), (max(1, forwards // 2), median)]:
        real = _run(tiny_checkpoint, tiny_world, tmp_path / f"rule{min_forward}_{threshold}",
                    stop_after_forward=min_forward, stop_threshold=threshold)
        for r in records:
            cut, measured = rule_metrics(r, min_forward, threshold), real[r["episode_id"]]
            assert {k: cut[k] for k in COMPARED} == pytest.approx({k: measured["metrics"][k] for k in COMPARED})
            assert bool(cut["stopped"]) == measured["stop"]
            call = stop_call(r, min_forward, threshold)
            if call is not None:  # no STOP before the rule's forward moves
                step = r["agent_call_steps"][call]
                assert sum(a == MOVE_FORWARD for a in r["actions"][:step]) >= min_forward
                assert measured["actions"] == [*r["actions"][:step], STOP]
            stopped += call is not None
    assert stopped > 0  # the rules did cut walks


def test_a_rule_that_never_fires_walks_the_never_stopping_walk(never_run, tiny_checkpoint, tiny_world, tmp_path):
    records = never_stopping_records(never_run)
    real = _run(tiny_checkpoint, tiny_world, tmp_path / "late", stop_after_forward=STEPS + 1)
    for r in records:
        assert real[r["episode_id"]]["actions"] == r["actions"] and stop_call(r, STEPS + 1) is None
    rows = score_rules(records, (0, STEPS + 1))
    assert rows[1]["stopped"] == 0 and rows[1]["steps"] == STEPS and rows[1]["SR"] == 0.0
    assert rows[1]["capped"] == 3  # a 16-step run cannot tell what these episodes would do by step 500
    assert rows[0]["capped"] == 3 - rows[0]["stopped"]
    assert rows[0]["gained"] == rows[0]["lost"] == 0 and rows[0]["sign_p"] == 1.0  # the argmax against itself
    assert rows[0]["episodes"] == 3 and rows[0]["SR_low"] <= rows[0]["SR"] + 1e-9 <= rows[0]["SR_high"] + 2e-9


def test_the_goal_view_ceiling_stops_at_the_first_call_that_sees_the_goal(never_run):
    records = never_stopping_records(never_run)
    views, hfov = goal_views(never_run, records)
    assert hfov == 90.0 and [v.goal.tolist() for v in views] == [r["goal"] for r in records]
    fired = 0
    for r, v in zip(records, views, strict=True):
        call = goal_view_call(r, v, 100.0, 360.0)  # anywhere in the landmark's (or the goal's) room
        sees = [v.sees(r["positions"][s], r["headings"][s], 100.0, 360.0) for s in r["agent_call_steps"]]
        assert call == (sees.index(True) if any(sees) else None)
        fired += call is not None
        assert goal_view_call(r, v, 1e-3, 1.0) is None  # a view that never sees: the never-stopping walk
    rows = score_goal_view(records, views, (1e-3, 100.0), 360.0)
    assert rows[0]["stopped"] == 0 and rows[0]["SR"] == 0.0 and rows[0]["capped"] == 3
    assert rows[1]["stopped"] == fired
    episodes = [cut_metrics(r, goal_view_call(r, v, 100.0, 360.0)) for r, v in zip(records, views, strict=True)]
    assert rows[1]["successes"] == sum(e["success"] for e in episodes)
    with pytest.raises(ValueError, match="one GoalView per record"):
        score_goal_view(records, views[:1], (1.0,), 90.0)


class _TwoRooms:
    """A house stub: room 0 at x < 1, room 1 at 1 <= x < 3, no room beyond (a corridor)."""

    @staticmethod
    def room_at(x: float, z: float) -> int:
        return 0 if x < 1.0 else 1 if x < 3.0 else -1


def test_the_goal_room_ceiling_waits_for_the_dwell_in_the_goal_s_room():
    xs = [0.0, 0.5, 1.0, 1.5, 3.5, 2.0, 2.5, 2.5]  # enters room 1 at step 2, leaves at 4, back from 5
    record = {"goal": [2.0, 0.0, 0.0], "positions": [[x, 0.0, 0.0] for x in xs],
              "agent_call_steps": [0, 2, 3, 4, 5, 6, 7]}
    assert goal_room_call(record, _TwoRooms(), 0) == 1  # step 2, the first in the room
    assert goal_room_call(record, _TwoRooms(), 1) == 2  # steps 2-3
    assert goal_room_call(record, _TwoRooms(), 2) == 6  # steps 5-7: leaving at step 4 restarts the count
    assert goal_room_call(record, _TwoRooms(), 3) is None
    assert goal_room_call({**record, "goal": [4.0, 0.0, 0.0]}, _TwoRooms(), 0) is None  # the goal is in no room
    with pytest.raises(ValueError, match="dwell must be >= 0"):
        goal_room_call(record, _TwoRooms(), -1)


def test_the_goal_room_ceiling_rows_cut_the_walk_there(never_run, tmp_path):
    import json

    from adageovln.cli import main

    records = never_stopping_records(never_run)
    houses = run_houses(never_run, records)
    rows = score_goal_room(records, houses, (0, STEPS + 1))
    calls = [goal_room_call(r, h, 0) for r, h in zip(records, houses, strict=True)]
    assert rows[0]["stopped"] == sum(c is not None for c in calls) and rows[0]["dwell"] == 0
    assert rows[0]["successes"] == sum(cut_metrics(r, c)["success"] for r, c in zip(records, calls, strict=True))
    assert rows[1]["stopped"] == 0 and rows[1]["capped"] == len(records)  # longer than the walk: never fires
    with pytest.raises(ValueError, match="one house per record"):
        score_goal_room(records, houses[:1])
    out = tmp_path / "rules.json"
    assert main(["stop-rules", str(never_run), "--min-forward", "0", "--goal-room", "0", "--out", str(out)]) == 0
    written = json.loads(out.read_text())["rows"]
    assert [r["rule"] for r in written] == ["argmax", "ceiling: in the goal's room for 0 steps"]
    assert written[1]["successes"] == rows[0]["successes"] and written[1]["stopped"] == rows[0]["stopped"]


@pytest.mark.parametrize("target", ["path_length", "displacement"])
def test_the_route_distance_rule_cut_from_the_walk_equals_runs_of_that_rule(never_run, tiny_checkpoint, tiny_world,
                                                                           tmp_path, target):
    """A model predicting the same distance for every instruction: the cut at the call where the
    dead-reckoned odometry reaches it (alone, and beside the argmax) equals an evaluation run with
    the rule, whose Agent tells blocked moves from unchanged frames."""
    records = never_stopping_records(never_run)
    which = 0 if target == "path_length" else 1
    reached = sorted(record_odometry(r["actions"], r["positions"])[-1][which] for r in records)
    budget = reached[len(reached) // 2] / 2  # some walks reach it within the run
    assert budget > 0
    model = RouteDistanceModel({}, math.log(budget), target, {"geometric_mean_m": budget})
    model.save(tmp_path / "distance.json")
    fired = 0
    for with_argmax in (False, True):
        rule = {"route_distance_model": str(tmp_path / "distance.json")}
        if not with_argmax:
            rule["stop_threshold"] = math.inf
        real = _run(tiny_checkpoint, tiny_world, tmp_path / f"distance_{with_argmax}", **rule)
        for r in records:
            call = route_distance_call(r, budget, target, with_argmax)
            cut, measured = cut_metrics(r, call), real[r["episode_id"]]
            assert {k: cut[k] for k in COMPARED} == pytest.approx({k: measured["metrics"][k] for k in COMPARED})
            assert measured["route_budget_m"] == pytest.approx(budget)
            if call is not None:
                step = r["agent_call_steps"][call]
                assert measured["actions"] == [*r["actions"][:step], STOP]
                if not with_argmax:
                    assert record_odometry(r["actions"], r["positions"])[step][which] >= budget
            fired += call is not None
    assert fired > 0
    rows = score_route_distance(records, model, (1.0, 1e6))
    assert [(row["factor"], row["with_argmax"]) for row in rows] == [(1.0, False), (1.0, True), (1e6, False), (1e6, True)]
    assert all(row["target"] == target for row in rows)
    assert rows[2]["stopped"] == 0 and rows[2]["capped"] == 3  # a distance never reached: the walk itself
    assert rows[3]["successes"] == score_rules(records, (0,))[0]["successes"]  # then only the argmax stops
    with pytest.raises(ValueError, match="factor must be > 0"):
        score_route_distance(records, model, (0.0,))
    with pytest.raises(ValueError, match="target must be one of"):
        route_distance_call(records[0], budget, "steps")


def test_bad_input_is_one_clear_error(never_run, tiny_checkpoint, tiny_world, tmp_path):
    stopping = tmp_path / "argmax"
    _run(tiny_checkpoint, tiny_world, stopping)
    with pytest.raises(DatasetError, match="--stop-threshold inf"):
        never_stopping_records(stopping)
    with pytest.raises(DatasetError, match="no config.json"):
        never_stopping_records(tmp_path / "missing")
    with pytest.raises(ValueError, match="stop_after_forward"):
        EvalConfig(stop_after_forward=-1)
    with pytest.raises(ValueError, match="stop_after_forward needs decoding"):
        EvalConfig(stop_after_forward=2, decoding="generate")
    with pytest.raises(ValueError, match="turn_when_blocked needs decoding"):
        EvalConfig(turn_when_blocked=True, decoding="generate")
    with pytest.raises(ValueError, match="route_distance_factor must be a positive number"):
        EvalConfig(route_distance_factor=-1.0)
    with pytest.raises(DatasetError, match="not a readable route-distance model"):
        _run(tiny_checkpoint, tiny_world, tmp_path / "no_model", route_distance_model=str(tmp_path / "missing.json"))
    assert not (tmp_path / "no_model").exists()  # found before the run folder is written
    with pytest.raises(ValueError, match="min_forward"):
        score_rules(never_stopping_records(never_run), (-1,))


def test_an_episode_whose_goal_is_unreachable_leaves_the_means_finite(never_run):
    """An episode whose every distance is unknown (the env found no path to the goal) scores 0 and
    is left out of NE, oracle NE and SPL, which stay the other episodes' means; it is counted."""
    records = never_stopping_records(never_run)
    lost = {**records[0], "distance_to_goal": [None] * len(records[0]["distance_to_goal"])}
    alone, with_lost = score_rules(records, (0,))[0], score_rules([*records, lost], (0,))[0]
    assert with_lost["non_finite"] == 1 and alone["non_finite"] == 0
    for key in ("NE", "oracle_NE", "SPL"):
        assert with_lost[key] == pytest.approx(alone[key])
    assert with_lost["successes"] == alone["successes"] and with_lost["episodes"] == 4
    assert "inf" not in markdown([with_lost]) and "nan" not in markdown([with_lost])
