"""How each episode ended: the split of failures that SR, OS and NE only show together.

An episode record (`evaluation.results`) carries its metrics (`success`, `oracle_success`: the
run's success distance was reached at some step), whether the policy answered STOP (`stop`) and
whether the runner forced it (`forced_stop`; `stop` is then False). From those every episode
falls in exactly one class:

- `success`: it stopped within the success distance;
- `stopped_after_passing`: it came within the success distance, then stopped outside it
  (the goal was reached and left: a late or missed stop);
- `passed_never_stopped`: it came within the success distance and never stopped (ran to the
  step limit: the goal was not recognised);
- `stopped_short`: it stopped without ever coming within the success distance (a false STOP);
- `never_near`: it never came within the success distance and never stopped (lost).

A forced STOP is the runner's, not the policy's, so it counts as "never stopped" here; a forced
STOP inside the success distance is still a success, as in the metrics. A non-finite metric (a
simulator without a geodesic) counts as not reached.

`stopped_short_progress` says how far the false STOPs came: the median step of the STOP, the
metres walked, the start's and the end's distance to the goal (the gain is start minus end). A
policy whose STOP follows the clock stops at about the same step whatever the distance.

In the built-in world an episode record also says whether the agent ever stood in a room other
than the one it started in (`left_start_room`) and whether its reference route does
(`route_leaves_start_room`); `start_room_exits` counts them. Session 30 found half of the shipped
policy's gate-C3 episodes ending inside the start room, every route leaving it.

Since session 32 such a record also says how far the walk got along its route's rooms
(`envs.world.subgoals.route_rooms_walked`); `route_room_progress` sums them up: whether the first
room entered after the start room is the route's next one (against what a random choice among
the start room's neighbours would give), the goal room reached, the whole route walked in order.
Session 32 found the shipped policy's first choice little better than chance.

For a dialogue checkpoint, `stop_turns` also says at which turn of its window each of the policy's
STOPs came: turn 0 is the window's re-prefill (memory frames + instruction, no earlier turn in
view), where the shipped policy's false STOPs gather (`docs/training.md`, session 19).
"""

from __future__ import annotations

import math
import statistics
from typing import Any

OUTCOMES = ("success", "stopped_after_passing", "passed_never_stopped", "stopped_short", "never_near")

OUTCOME_LABELS = {
    "success": "stopped within the success distance",
    "stopped_after_passing": "came within it, stopped outside it",
    "passed_never_stopped": "came within it, never stopped",
    "stopped_short": "stopped, never came within it",
    "never_near": "never came within it, never stopped",
}


def episode_outcome(record: dict[str, Any]) -> str:
    """The class of one episode record (one of `OUTCOMES`)."""
    metrics = record["metrics"]
    if metrics["success"] >= 0.5:
        return "success"
    if metrics["oracle_success"] >= 0.5:
        return "stopped_after_passing" if record["stop"] else "passed_never_stopped"
    return "stopped_short" if record["stop"] else "never_near"


def outcome_counts(records: list[dict[str, Any]]) -> dict[str, int]:
    """Episodes per class, every class present (0 when none): {outcome: count}."""
    counts = dict.fromkeys(OUTCOMES, 0)
    for record in records:
        counts[episode_outcome(record)] += 1
    return counts


def outcome_line(counts: dict[str, int]) -> str:
    """One printable line: each class's count and share of the episodes."""
    total = sum(counts.values())
    if not total:
        return "episode outcomes: no episodes"
    parts = [f"{OUTCOME_LABELS[name]} {counts[name]} ({100.0 * counts[name] / total:.0f}%)" for name in OUTCOMES]
    return "episode outcomes: " + "; ".join(parts)


def stop_turns(records: list[dict[str, Any]], window_turns: int) -> dict[str, Any]:
    """Where in its dialogue window of `window_turns` turns each policy STOP came.

    A record's agent calls are its turns (`agent_call_steps`, one per call); a STOP ends the
    episode, so it is the last call, turn (calls − 1) mod `window_turns` of window
    (calls − 1) // `window_turns`. Forced STOPs and episodes without a STOP are left out.
    Returns {"window_turns": W, "stops": n, "by_turn": [count at turn 0, …, turn W − 1],
    "first_window": STOPs in window 0}.
    """
    if window_turns < 1:
        raise ValueError(f"window_turns must be >= 1, got {window_turns}")
    by_turn = [0] * window_turns
    first_window = 0
    for record in records:
        if not record["stop"]:
            continue
        call = len(record["agent_call_steps"]) - 1
        by_turn[call % window_turns] += 1
        first_window += call < window_turns
    return {"window_turns": window_turns, "stops": sum(by_turn), "by_turn": by_turn, "first_window": first_window}


def stop_turns_line(counts: dict[str, Any]) -> str:
    """One printable line of `stop_turns`: the share at the window's first turn against a uniform spread."""
    stops, width = counts["stops"], counts["window_turns"]
    if not stops:
        return f"policy STOPs by turn of the {width}-turn dialogue window: none"
    turns = " ".join(f"{t}:{n}" for t, n in enumerate(counts["by_turn"]) if n)
    return (f"policy STOPs by turn of the {width}-turn dialogue window: {turns}; at turn 0 (re-prefill) "
            f"{counts['by_turn'][0]} of {stops} ({100.0 * counts['by_turn'][0] / stops:.0f}%, "
            f"{100.0 / width:.0f}% if spread evenly), in the first window {counts['first_window']}")


def start_room_exits(records: list[dict[str, Any]]) -> dict[str, int] | None:
    """Over the records whose route leaves its start room (`route_leaves_start_room`): how many
    (`episodes`), in how many the agent left it too (`left`) and succeeded (`left_success`), and
    how many of the others the policy ended with a STOP inside it (`stopped_inside`). None when no
    record carries the fields (another simulator, a run from before session 30)."""
    if not any("left_start_room" in r for r in records):
        return None
    rows = [r for r in records if r.get("route_leaves_start_room")]
    left = [r for r in rows if r["left_start_room"]]
    return {"episodes": len(rows), "left": len(left), "left_success": sum(r["metrics"]["success"] >= 0.5 for r in left),
            "stopped_inside": sum(bool(r["stop"]) for r in rows if not r["left_start_room"])}


def start_room_line(exits: dict[str, int]) -> str:
    """One printable line of `start_room_exits`."""
    n, left = exits["episodes"], exits["left"]
    if not n:
        return "start room: no route leaves it"
    rate = f", SR among them {100.0 * exits['left_success'] / left:.0f}%" if left else ""
    return (f"start room: the route leaves it in {n} episodes, the agent in {left} ({100.0 * left / n:.0f}%{rate}); "
            f"{exits['stopped_inside']} of the other {n - left} ended with a STOP inside it")


def route_room_progress(records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Over the records carrying the route-room fields (`route_rooms_walked`): `episodes`, the walks
    that left the start room on a route that does (`left`), how many of those entered the route's
    next room first (`first_on_route`) and what a random neighbour would give them (`first_chance`:
    the sum of 1 / neighbours, an expected count), how many reached the goal room (`goal_room`) and
    walked the whole route in order (`whole_route`), and the mean share of the route's rooms reached
    in order (`share`). None when no record carries them (another simulator, a run before session 32)."""
    rows = [r for r in records if "route_rooms" in r]
    if not rows:
        return None
    left = [r for r in rows if r["first_room_on_route"] is not None]
    return {"episodes": len(rows), "left": len(left), "first_on_route": sum(bool(r["first_room_on_route"]) for r in left),
            "first_chance": sum(1.0 / max(int(r["start_room_neighbours"]), 1) for r in left),
            "goal_room": sum(bool(r["reached_goal_room"]) for r in rows),
            "whole_route": sum(r["route_rooms_reached"] == r["route_rooms"] for r in rows),
            "share": sum(r["route_rooms_reached"] / r["route_rooms"] for r in rows) / len(rows)}


def route_room_line(progress: dict[str, Any]) -> str:
    """One printable line of `route_room_progress`."""
    n, left = progress["episodes"], progress["left"]
    first = (f"; of the {left} walks that left the start room, {progress['first_on_route']} "
             f"({100.0 * progress['first_on_route'] / left:.0f}%) entered the route's next room first "
             f"(a random neighbour: {100.0 * progress['first_chance'] / left:.0f}%)") if left else ""
    return (f"route rooms: the goal room reached in {progress['goal_room']} of {n} episodes, the whole route in order "
            f"in {progress['whole_route']}, {100.0 * progress['share']:.0f}% of its rooms on average{first}")


def stopped_short_progress(records: list[dict[str, Any]]) -> dict[str, Any]:
    """How far the `stopped_short` episodes came before their false STOP (medians over those
    with a finite distance to the goal at the start and the end; a record's `distance_to_goal` is
    `[steps + 1]`, one per position). Returns {"episodes": n, "stop_step", "path_length_m",
    "start_distance_m", "end_distance_m", "gain_m"}, the medians None when n is 0."""
    rows = []
    for record in records:
        distances = record.get("distance_to_goal") or []
        if episode_outcome(record) != "stopped_short" or not distances:
            continue
        start, end = float(distances[0]), float(distances[-1])
        if math.isfinite(start) and math.isfinite(end):
            rows.append((int(record["steps"]), float(record["metrics"]["path_length"]), start, end, start - end))
    keys = ("stop_step", "path_length_m", "start_distance_m", "end_distance_m", "gain_m")
    medians = [statistics.median(column) for column in zip(*rows, strict=True)] if rows else [None] * len(keys)
    return {"episodes": len(rows), **dict(zip(keys, medians, strict=True))}


def stopped_short_line(progress: dict[str, Any]) -> str:
    """One printable line of `stopped_short_progress`."""
    if not progress["episodes"]:
        return "false STOPs (stopped, never came within it): none"
    return (f"false STOPs ({progress['episodes']} episodes, medians): STOP at step {progress['stop_step']:g} after "
            f"{progress['path_length_m']:.2f} m walked; {progress['start_distance_m']:.2f} m from the goal at the start, "
            f"{progress['end_distance_m']:.2f} m at the STOP (gain {progress['gain_m']:+.2f} m)")
