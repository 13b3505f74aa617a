"""Episode outcome classes: each record falls in exactly one, and the counts agree with SR and OS."""

from __future__ import annotations

import math

import pytest

from adageovln.evaluation.outcomes import (
    OUTCOMES,
    episode_outcome,
    outcome_counts,
    outcome_line,
    route_room_line,
    route_room_progress,
    start_room_exits,
    start_room_line,
    stop_turns,
    stop_turns_line,
    stopped_short_line,
    stopped_short_progress,
)
from adageovln.evaluation.results import summarize


def _record(success: float, oracle: float, stop: bool, forced: bool = False) -> dict:
    return {"metrics": {"success": success, "oracle_success": oracle}, "stop": stop, "forced_stop": forced}


@pytest.mark.parametrize(("success", "oracle", "stop", "forced", "expected"), [
    (1.0, 1.0, True, False, "success"),
    (1.0, 1.0, False, True, "success"),  # a forced STOP inside the radius is a success, as in SR
    (0.0, 1.0, True, False, "stopped_after_passing"),
    (0.0, 1.0, False, False, "passed_never_stopped"),
    (0.0, 1.0, False, True, "passed_never_stopped"),  # the runner's STOP is not the policy's
    (0.0, 0.0, True, False, "stopped_short"),
    (0.0, 0.0, False, False, "never_near"),
    (math.nan, math.nan, True, False, "stopped_short"),  # no geodesic: not reached
])
def test_each_record_has_its_class(success, oracle, stop, forced, expected):
    assert episode_outcome(_record(success, oracle, stop, forced)) == expected


def test_counts_cover_every_class_and_agree_with_sr_and_os():
    records = [_record(1, 1, True), _record(0, 1, True), _record(0, 1, False), _record(0, 1, False),
               _record(0, 0, True), _record(0, 0, True), _record(0, 0, True), _record(0, 0, False)]
    counts = outcome_counts(records)
    assert list(counts) == list(OUTCOMES)
    assert counts == {"success": 1, "stopped_after_passing": 1, "passed_never_stopped": 2, "stopped_short": 3,
                      "never_near": 1}
    n = len(records)
    sr = sum(r["metrics"]["success"] for r in records) / n
    os_ = sum(r["metrics"]["oracle_success"] for r in records) / n
    assert counts["success"] / n == sr
    assert (counts["success"] + counts["stopped_after_passing"] + counts["passed_never_stopped"]) / n == os_
    assert outcome_counts([]) == dict.fromkeys(OUTCOMES, 0)
    line = outcome_line(counts)
    assert "never stopped 2 (25%)" in line and "stopped, never came within it 3 (38%)" in line
    assert outcome_line(outcome_counts([])) == "episode outcomes: no episodes"


def test_summary_carries_the_counts(tiny_checkpoint, tiny_world, tmp_path):
    from eval_support import eval_config

    from adageovln.evaluation.results import read_records
    from adageovln.evaluation.runner import Shard, run_eval
    from adageovln.evaluation.tables import run_report

    summary = run_eval(eval_config(tiny_checkpoint, tiny_world, tmp_path / "run", num_episodes=3, max_steps=5),
                       shard=Shard(0, 1))
    records = read_records(tmp_path / "run" / "episodes.jsonl")
    assert summary["outcomes"] == outcome_counts(records) == summarize(records)["outcomes"]
    assert sum(summary["outcomes"].values()) == summary["episodes"] == 3
    assert summary["outcomes"]["success"] == round(3 * summary["metrics"]["mean"]["success"])
    assert outcome_line(summary["outcomes"]) in run_report(summary)
    from adageovln.envs.world.subgoals import left_room, route_rooms_walked, route_waypoints
    from adageovln.evaluation.runner import make_env

    env, episodes, _ = make_env(eval_config(tiny_checkpoint, tiny_world, tmp_path / "run"))
    by_id = {str(e.episode_id): e for e in episodes}
    for record in records:  # recomputed from the recorded positions and the route
        env.reset(by_id[record["episode_id"]])
        start = env.house.room_at(float(record["positions"][0][0]), float(record["positions"][0][2]))
        assert record["left_start_room"] == left_room(env.house, start, record["positions"])
        route = route_waypoints(env, by_id[record["episode_id"]])
        assert record["route_leaves_start_room"] == left_room(env.house, start, route)
        walked = route_rooms_walked(env.house, [record["positions"][0], *route], record["positions"])
        assert {k: record[k] for k in walked} == walked and 1 <= walked["route_rooms_reached"] <= walked["route_rooms"]
    env.close()
    assert summary["route_rooms"] == route_room_progress(records)
    assert route_room_line(summary["route_rooms"]) in run_report(summary)
    assert summary["start_room"] == start_room_exits(records)
    assert start_room_line(summary["start_room"]) in run_report(summary)
    assert summary["rate_intervals"]["success"]["episodes"] == 3
    assert "Wilson 95% intervals: SR " in run_report(summary)


def _calls(calls: int, stop: bool, forced: bool = False) -> dict:
    return {"agent_call_steps": list(range(calls)), "stop": stop, "forced_stop": forced}


def test_stop_turns_place_each_policy_stop_in_its_window():
    # STOPs at calls 16 (turn 0 of window 1), 32 (turn 0 of window 2), 5 (turn 5 of window 0) and
    # 20 (turn 4 of window 1); a forced STOP and a timeout are not the policy's
    records = [_calls(17, True), _calls(33, True), _calls(6, True), _calls(21, True),
               _calls(40, False, forced=True), _calls(500, False)]
    counts = stop_turns(records, 16)
    assert counts["stops"] == 4 and counts["first_window"] == 1
    assert counts["by_turn"][0] == 2 and counts["by_turn"][5] == 1 and counts["by_turn"][4] == 1
    assert sum(counts["by_turn"]) == 4 and len(counts["by_turn"]) == 16
    line = stop_turns_line(counts)
    assert "0:2 4:1 5:1" in line and "2 of 4 (50%, 6% if spread evenly)" in line and "first window 1" in line
    assert stop_turns(records, 1)["by_turn"] == [4]  # one-turn windows: every STOP at a re-prefill
    assert stop_turns_line(stop_turns([_calls(9, False)], 4)).endswith("none")
    with pytest.raises(ValueError, match="window_turns must be >= 1"):
        stop_turns(records, 0)


def _walk(distances: list[float], walked: float, stop: bool = True, success: float = 0.0, oracle: float = 0.0) -> dict:
    return {"metrics": {"success": success, "oracle_success": oracle, "path_length": walked}, "stop": stop,
            "forced_stop": False, "steps": len(distances) - 1, "distance_to_goal": distances}


def test_stopped_short_progress_takes_medians_over_the_false_stops_only():
    records = [
        _walk([8.0, 7.5, 7.0, 7.25], 1.0),  # false STOP at step 3, gain 0.75
        _walk([6.0, 6.5, 5.0], 2.0),  # false STOP at step 2, gain 1.0
        _walk([9.0] * 6, 0.0),  # false STOP at step 5, gain 0
        _walk([5.0, 2.0], 3.0, success=1.0, oracle=1.0),  # a success: left out
        _walk([7.0, 6.0, 5.0, 4.0], 3.0, stop=False),  # never near, never stopped: left out
        _walk([math.inf, 3.5], 0.5),  # no finite start distance: left out
    ]
    progress = stopped_short_progress(records)
    assert progress == {"episodes": 3, "stop_step": 3, "path_length_m": 1.0, "start_distance_m": 8.0,
                        "end_distance_m": 7.25, "gain_m": 0.75}
    line = stopped_short_line(progress)
    assert "3 episodes" in line and "step 3 " in line and "gain +0.75 m" in line
    empty = stopped_short_progress(records[3:5])
    assert empty["episodes"] == 0 and empty["gain_m"] is None
    assert stopped_short_line(empty) == "false STOPs (stopped, never came within it): none"


def test_start_room_exits_count_the_routes_that_leave_and_the_agents_that_follow():
    def rec(route_leaves, left, success=0.0, stop=True):
        return {**_record(success, success, stop), "route_leaves_start_room": route_leaves, "left_start_room": left}

    records = [rec(True, True, 1.0), rec(True, True), rec(True, False), rec(True, False, stop=False),
               rec(False, False, 1.0)]  # the last route ends in its start room: left out
    exits = start_room_exits(records)
    assert exits == {"episodes": 4, "left": 2, "left_success": 1, "stopped_inside": 1}
    assert start_room_line(exits) == ("start room: the route leaves it in 4 episodes, the agent in 2 (50%, SR among "
                                      "them 50%); 1 of the other 2 ended with a STOP inside it")
    assert start_room_exits([_record(1.0, 1.0, True)]) is None  # habitat, or a run before the fields
    assert start_room_line(start_room_exits([rec(False, True)])) == "start room: no route leaves it"


def _rooms_in_a_row():
    """Four 2 m rooms along x (0: [0, 2], 1: [2, 4], 2: [4, 6], 3: [6, 8]); doorways 0-1, 1-2, 2-3 and 1-3."""
    from adageovln.envs.world.house import Doorway, House, Room

    rooms = [Room(i, "hallway", (2.0 * i, 0.0, 2.0 * i + 2.0, 2.0), "plain", (0.5,) * 3, "plain", (0.8,) * 3)
             for i in range(4)]
    doors = [Doorway((a, b), "x", (2.0 * b, 1.0), 0.9) for a, b in ((0, 1), (1, 2), (2, 3), (1, 3))]
    return House("row", 8.0, 2.0, 2.5, rooms, doors, [], [])


def _at(*xs):
    return [(x, 0.0, 1.0) for x in xs]


def test_route_rooms_walked_follows_the_route_room_by_room():
    from adageovln.envs.world.subgoals import room_sequence, route_rooms_walked

    house = _rooms_in_a_row()
    route = _at(0.5, 1.5, 2.5, 3.5, 4.5, 5.5)  # rooms 0, 1, 2
    assert room_sequence(house, _at(0.5, 1.0, 2.0, 2.5, 9.0, 4.5)) == [0, 1, 2]  # repeats and no room dropped
    assert route_rooms_walked(house, route, _at(0.5, 2.5, 4.5)) == {
        "route_rooms": 3, "route_rooms_reached": 3, "reached_goal_room": True, "first_room_on_route": True,
        "start_room_neighbours": 1}
    detour = route_rooms_walked(house, _at(2.5, 4.5), _at(2.5, 0.5, 2.5, 6.5, 4.5))  # from room 1: 0, back, 3, then 2
    assert detour["route_rooms_reached"] == 2 and detour["first_room_on_route"] is False
    assert detour["start_room_neighbours"] == 3 and detour["reached_goal_room"]
    stayed = route_rooms_walked(house, route, _at(0.5, 1.5))
    assert stayed["route_rooms_reached"] == 1 and stayed["first_room_on_route"] is None
    assert not stayed["reached_goal_room"]
    with pytest.raises(ValueError, match="stand in a room"):
        route_rooms_walked(house, route, _at(9.0))


def test_route_room_progress_sums_the_walks_up():
    def rec(reached, length, first, neighbours, goal):
        return {**_record(0.0, 0.0, True), "route_rooms": length, "route_rooms_reached": reached,
                "first_room_on_route": first, "start_room_neighbours": neighbours, "reached_goal_room": goal}

    records = [rec(3, 3, True, 2, True), rec(1, 3, False, 2, False), rec(2, 4, True, 4, False), rec(1, 2, None, 1, False)]
    progress = route_room_progress(records)
    assert progress == {"episodes": 4, "left": 3, "first_on_route": 2, "first_chance": 1.25, "goal_room": 1,
                        "whole_route": 1, "share": pytest.approx((1 + 1 / 3 + 0.5 + 0.5) / 4)}
    assert route_room_line(progress) == (
        "route rooms: the goal room reached in 1 of 4 episodes, the whole route in order in 1, 58% of its rooms on "
        "average; of the 3 walks that left the start room, 2 (67%) entered the route's next room first (a random "
        "neighbour: 42%)")
    assert route_room_progress([_record(1.0, 1.0, True)]) is None  # habitat, or a run before the fields
