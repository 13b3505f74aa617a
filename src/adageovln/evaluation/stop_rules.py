"""Score the Agent's STOP rules exactly from one evaluation run in which the agent never stopped.

A STOP rule decides only when to answer STOP; until it does, the agent answers the best of the
other actions, which is what the never-stopping agent (`eval --stop-threshold inf`) does at every
call. So every rule walks the never-stopping walk up to the first call at which it stops, and one
such run scores every rule on the same episodes exactly. Its records hold per call `p_stop`
(P(STOP) over the actions' first tokens) and `stop_won` (STOP's first token tops the others: the
argmax answers STOP), beside `agent_call_steps` and the walk.

A rule is (`min_forward` N, `threshold` t): STOP at the first call after at least N MOVE_FORWARD
actions (the Agent's `stop_after_forward`; 0: from the first call) at which the argmax answers
STOP (t None) or P(STOP) >= t (`stop_threshold`). The episode of a rule is the never-stopping
record cut there: the actions before that call and a STOP, the positions up to it (the STOP adds
the same position once more, as the env records it). A rule that never fires keeps the whole
record: the walk of the never-stopping run, a failure at the step limit. A never-stopping run
with a shorter limit than VLN-CE's 500 steps (`eval --max-steps 200`: such walks are the costly
part) scores every rule that fires within it exactly; one that has not fired by then is counted
`capped` and as a failure there, so SR is then a lower bound by at most the capped share.

- `stop_call(record, min_forward, threshold)` → the call index at which the rule stops, or None.
- `rule_metrics(record, min_forward, threshold)` → the episode's metrics (`envs.measures.
  episode_metrics`, without DTW: the gt file is not read), whether it stopped and whether it was
  `capped`.
- `score_rules(records, min_forwards, thresholds)` → one row per rule: SR with its Wilson interval,
  OS, NE, oracle NE, SPL, mean steps, how many stopped, and against the plain argmax on the same
  episodes the successes gained and lost with their sign-test p.
- `never_stopping_records(run_dir)`: the records of such a run, or one clear error.

The route-distance rule (`eval --stop-at-route-distance MODEL --route-distance-factor f`, the
Agent's `route_distance`): `route_distance_call(record, budget_m, target, with_argmax)` is the first
call at which the agent's dead-reckoned odometry before it (`policy.odometry.record_odometry`: the
path its forward moves covered, or its straight-line distance from the start, as `target` says; a
forward move that left the recorded position unchanged was blocked, which the Agent tells from the
unchanged frame) has reached `budget_m` (f × the model's prediction from the record's
instruction), or with `with_argmax` also the first at which the argmax answers STOP, whichever
comes first; `score_route_distance(records, model, factors)` scores both variants per factor like
the rules above (alone: what the run `--stop-threshold inf --stop-at-route-distance ...` gives).

Ceilings (the built-in world only): `goal_view_call(record, view, max_distance, hfov_deg)` is the
first call at which the agent sees the instruction's goal landmark within `max_distance` m
(`adageovln.envs.world.goal_view`); `score_goal_view(records, views, distances, hfov_deg)` scores
"STOP there" like the rules above. That rule knows the goal, so no agent has it: it is what a
perfect goal detector would score on this walk, an upper bound for any STOP that reads the view,
and what is left beyond it is the walk's (it never came near, or never faced the landmark).
`goal_views(run_dir, records)` builds each episode's `GoalView` from the run's world.
`goal_room_call(record, house, dwell)` is the first call before which the agent has stood in the
goal's room for the last `dwell` steps (its position at the call and the `dwell` before it);
`score_goal_room(records, houses, dwells)` scores "STOP there": what a perfect room classifier
would give a STOP that waits to be in the goal's room, which knows the room but not where in it
the goal is (`run_houses(run_dir, records)`: each record's house).

The goal-room rule (`eval --stop-in-goal-room WORDS --goal-room-calls N --goal-room-threshold p
--goal-room-after a`, the Agent's `goal_room`), for a run of a policy whose sub-goal head predicts
the room it stands in: `goal_room_head_call(record, room, calls, threshold, after_m, odometry,
target)` is the first call at which the recorded head probabilities (`subgoal_probs`) gave the
goal's room type `room` at least `threshold` at each of the last `calls` calls, once the odometry
before it has reached `after_m`; `score_goal_room_head(records, words, calls, thresholds, afters,
route_model, route_factor)` scores every combination, with the route-distance model's own STOP at
`route_factor` beside it (whichever first; None: the room rule alone) as the Agent runs the two.

Tune a rule on one split (val_seen, or training paths), report it on another.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from adageovln.constants import MAX_STEPS, MOVE_FORWARD
from adageovln.errors import DatasetError

DEFAULT_MIN_FORWARDS = (0, 4, 8, 12, 16, 20, 24, 28, 32, 40, 48)


def never_stopping_records(run_dir: str | Path) -> list[dict[str, Any]]:
    """The finished episode records of an `eval --stop-threshold inf` run folder."""
    from adageovln.evaluation.config import EvalConfig
    from adageovln.evaluation.results import run_records

    run = Path(run_dir)
    config_file = run / "config.json"
    if not config_file.is_file():
        raise DatasetError(f"{run}: no config.json; pass the folder of an `adageovln eval --stop-threshold inf` run")
    config = EvalConfig.load(config_file)
    if config.stop_threshold != math.inf or config.stop_after_forward:
        raise DatasetError(f"{run} ran with stop_threshold={config.stop_threshold}, stop_after_forward="
                           f"{config.stop_after_forward}: STOP rules are scored from a run whose agent never stopped "
                           "(`adageovln eval ... --stop-threshold inf`)")
    records = run_records(run)
    if not records:
        raise DatasetError(f"{run} holds no finished episodes yet")
    for r in records:
        if "p_stop" not in r or "stop_won" not in r:
            raise DatasetError(f"{run}: episode {r.get('episode_id')!r} has no per-call p_stop / stop_won (recorded "
                               "before they were); rerun the evaluation with this version")
    return records


def stop_call(record: dict[str, Any], min_forward: int = 0, threshold: float | None = None) -> int | None:
    """Index of the first call at which the rule (`min_forward`, `threshold`) answers STOP, or None."""
    actions, steps = record["actions"], record["agent_call_steps"]
    forwards, seen = 0, 0
    for call, step in enumerate(steps):
        forwards += sum(a == MOVE_FORWARD for a in actions[seen:step])
        seen = step
        if forwards < min_forward:
            continue
        fires = record["stop_won"][call] if threshold is None else record["p_stop"][call] >= threshold
        if fires:
            return call
    return None


def cut_metrics(record: dict[str, Any], call: int | None) -> dict[str, float]:
    """The episode of a rule that answers STOP at `call` (None: never), cut from the never-stopping
    `record`: its metrics (success, oracle success, NE, oracle NE, SPL, path length, steps),
    `stopped` (0/1) and `capped` (1: the rule did not fire within a run shorter than VLN-CE's
    `MAX_STEPS`, whose episode would go on)."""
    from adageovln.envs.measures import episode_metrics

    positions = record["positions"]
    distances = [math.inf if d is None else float(d) for d in record["distance_to_goal"]]
    if call is None:
        out = episode_metrics(positions, distances, bool(record["stop"]), with_dtw=False)
    else:
        step = record["agent_call_steps"][call]
        out = episode_metrics([*positions[: step + 1], positions[step]], [*distances[: step + 1], distances[step]],
                              True, with_dtw=False)
    capped = call is None and record["steps"] < MAX_STEPS
    return {**out, "stopped": float(call is not None), "capped": float(capped)}


def rule_metrics(record: dict[str, Any], min_forward: int = 0, threshold: float | None = None) -> dict[str, float]:
    """`cut_metrics` of the rule (`min_forward`, `threshold`) on the never-stopping `record`."""
    return cut_metrics(record, stop_call(record, min_forward, threshold))


def route_distance_call(record: dict[str, Any], budget_m: float, target: str = "path_length",
                        with_argmax: bool = False, odometry: list[tuple[float, float]] | None = None) -> int | None:
    """Index of the first call before which the agent's odometry of kind `target` has reached
    `budget_m` metres (or, `with_argmax`, at which the argmax answers STOP if that comes first),
    or None. `odometry`: the record's `record_odometry`, when the caller has it already."""
    from adageovln.policy.odometry import record_odometry
    from adageovln.policy.route_distance import TARGETS, check_target

    check_target(target)
    if odometry is None:
        odometry = record_odometry(record["actions"], record["positions"])
    which = TARGETS.index(target)  # record_odometry's (path, displacement) follow TARGETS' order
    for call, step in enumerate(record["agent_call_steps"]):
        if odometry[step][which] >= budget_m or (with_argmax and record["stop_won"][call]):
            return call
    return None


def score_route_distance(records: list[dict[str, Any]], model, factors=(1.0,)) -> list[dict[str, Any]]:
    """Per factor f, two rows: "STOP at f × the distance `model` (a `RouteDistanceModel`) predicts
    from the instruction", alone and beside the argmax (`route_distance_call` with the model's
    target), scored like `score_rules` rows (`target`, `factor`, `with_argmax`)."""
    if not records:
        raise ValueError("score_route_distance needs at least one never-stopping episode record")
    from adageovln.policy.odometry import record_odometry

    argmax = argmax_successes(records)
    predicted = [model.predict(r["instruction"]) for r in records]
    odometries = [record_odometry(r["actions"], r["positions"]) for r in records]  # once, for every row
    rows = []
    for f in factors:
        if not f > 0:
            raise ValueError(f"score_route_distance: a factor must be > 0, got {f}")
        for with_argmax in (False, True):
            episodes = [cut_metrics(r, route_distance_call(r, f * distance, model.target, with_argmax, odometry))
                        for r, distance, odometry in zip(records, predicted, odometries, strict=True)]
            label = f"at {f:g} x the predicted {model.target.replace('_', ' ')}" + (", or the argmax" if with_argmax else "")
            rows.append({**rule_row(label, episodes, argmax), "target": model.target, "factor": f,
                         "with_argmax": with_argmax})
    return rows


def goal_view_call(record: dict[str, Any], view, max_distance: float, hfov_deg: float) -> int | None:
    """Index of the first call at whose pose `view` (the episode's `GoalView`) sees the goal's
    landmark within `max_distance` m, or None."""
    positions, headings = record["positions"], record["headings"]
    for call, step in enumerate(record["agent_call_steps"]):
        if view.sees(positions[step], headings[step], max_distance, hfov_deg):
            return call
    return None


def goal_room_call(record: dict[str, Any], house, dwell: int = 0) -> int | None:
    """Index of the first call at whose step s the positions of steps s - `dwell` .. s all lie in
    the room of the record's goal (`house.room_at`), or None (also where the goal is in no room)."""
    if dwell < 0:
        raise ValueError(f"goal_room_call: dwell must be >= 0 steps, got {dwell}")
    goal_room = house.room_at(float(record["goal"][0]), float(record["goal"][2]))
    if goal_room < 0:
        return None
    runs, run = [], 0  # runs[s]: consecutive steps in the goal's room up to step s
    for p in record["positions"]:
        run = run + 1 if house.room_at(float(p[0]), float(p[2])) == goal_room else 0
        runs.append(run)
    for call, step in enumerate(record["agent_call_steps"]):
        if runs[step] > dwell:
            return call
    return None


def score_goal_room(records: list[dict[str, Any]], houses: list, dwells=(0,)) -> list[dict[str, Any]]:
    """One row per dwell N: the ceiling rule "STOP once in the goal's room for N steps"
    (`goal_room_call`; `houses[i]` is `records[i]`'s house), scored like `score_rules` rows
    (`dwell`)."""
    if not records or len(houses) != len(records):
        raise ValueError(f"score_goal_room needs one house per record, got {len(houses)} for {len(records)}")
    argmax = argmax_successes(records)
    rows = []
    for n in dwells:
        episodes = [cut_metrics(r, goal_room_call(r, h, n)) for r, h in zip(records, houses, strict=True)]
        rows.append({**rule_row(f"ceiling: in the goal's room for {n} steps", episodes, argmax), "dwell": n})
    return rows


def goal_room_head_call(record: dict[str, Any], room: int | None, calls: int, threshold: float,
                        after_m: float = 0.0, odometry: list[tuple[float, float]] | None = None,
                        target: str = "path_length") -> int | None:
    """Index of the first call at which the record's `here` head gave class `room` at least
    `threshold` at each of the last `calls` calls and the odometry of kind `target` before it had
    reached `after_m` (needs `odometry`, the record's `record_odometry`, when `after_m` > 0), or
    None (also where `room` is None: the instruction names no room)."""
    from adageovln.policy.route_distance import TARGETS

    if room is None:
        return None
    if record.get("subgoal_target") != "here":
        raise DatasetError(f"episode {record.get('episode_id')}: the goal-room rule reads a 'here' sub-goal head's "
                           f"probabilities; this run's head is {record.get('subgoal_target')!r} (evaluate a policy with "
                           "one: `train --heads-only --subgoal-target here`)")
    which = TARGETS.index(target)
    run = 0
    for call, (step, probs) in enumerate(zip(record["agent_call_steps"], record["subgoal_probs"], strict=True)):
        run = run + 1 if probs[room] >= threshold else 0
        if run >= calls and (after_m <= 0 or odometry[step][which] >= after_m):
            return call
    return None


def route_fallback_calls(records: list[dict[str, Any]], route_model, route_factor: float | None,
                         odometries: list | None = None) -> list[int | None]:
    """Per record, the call at which the route-distance STOP at `route_factor` × `route_model`'s
    prediction fires alone (`route_distance_call`), the rule another STOP rule runs beside; all
    None without a factor. `odometries`: the records' `record_odometry`, when the caller has them."""
    if route_factor is None:
        return [None] * len(records)
    from adageovln.policy.odometry import record_odometry

    if odometries is None:
        odometries = [record_odometry(r["actions"], r["positions"]) for r in records]
    return [route_distance_call(r, route_factor * route_model.predict(r["instruction"]), route_model.target, False, o)
            for r, o in zip(records, odometries, strict=True)]


def score_goal_room_head(records: list[dict[str, Any]], words, calls=(4,), thresholds=(0.5,), afters=(0.0,),
                         route_model=None, route_factor: float | None = None) -> list[dict[str, Any]]:
    """One row per (calls, threshold, after): the goal-room rule (`goal_room_head_call`; `words` a
    `GoalRoomWords`, `after` a fraction of `route_model`'s prediction, > 0 needs the model), with
    the route-distance STOP at `route_factor` × the prediction beside it when that is given;
    scored like `score_rules` rows (`calls`, `threshold`, `after`, `route_factor`)."""
    if not records:
        raise ValueError("score_goal_room_head needs at least one never-stopping episode record")
    if route_model is None and (route_factor is not None or any(a > 0 for a in afters)):
        raise ValueError("score_goal_room_head: an after > 0 or a route_factor needs a route-distance model")
    from adageovln.policy.odometry import record_odometry

    argmax = argmax_successes(records)
    rooms = [words.room(r["instruction"]) for r in records]
    predicted = [route_model.predict(r["instruction"]) if route_model else 0.0 for r in records]
    odometries = [record_odometry(r["actions"], r["positions"]) for r in records]
    target = route_model.target if route_model else "path_length"
    fallback = route_fallback_calls(records, route_model, route_factor, odometries)
    rows = []
    for n in calls:
        for p in thresholds:
            for a in afters:
                episodes = []
                for r, room, d, o, f in zip(records, rooms, predicted, odometries, fallback, strict=True):
                    hits = [c for c in (goal_room_head_call(r, room, n, p, a * d, o, target), f) if c is not None]
                    episodes.append(cut_metrics(r, min(hits) if hits else None))
                label = f"goal room: head >= {p:g} at {n} calls" + (f", after {a:g} x the prediction" if a else "") + \
                    (f"; or at {route_factor:g} x the predicted {target.replace('_', ' ')}" if route_factor else "")
                rows.append({**rule_row(label, episodes, argmax), "calls": n, "threshold": p, "after": a,
                             "route_factor": route_factor})
    return rows


def argmax_successes(records: list[dict[str, Any]]) -> list[float]:
    """Each record's success under the plain argmax: the baseline every row is paired with."""
    return [rule_metrics(r)["success"] for r in records]


def rule_row(rule: str, episodes: list[dict[str, float]], argmax: list[float]) -> dict[str, Any]:
    from adageovln.evaluation.metrics import wilson_interval
    from adageovln.evaluation.paired import sign_test_p

    n = len(episodes)
    successes = int(sum(e["success"] for e in episodes))
    gained = sum(e["success"] > a for e, a in zip(episodes, argmax, strict=True))
    lost = sum(e["success"] < a for e, a in zip(episodes, argmax, strict=True))
    low, high = wilson_interval(successes, n)
    def finite_mean(key: str, scale: float = 1.0) -> float | None:
        """Mean over the episodes where `key` is finite (an unreachable goal gives inf / nan), None if none."""
        values = [scale * e[key] for e in episodes if math.isfinite(e[key])]
        return sum(values) / len(values) if values else None

    return {
        "rule": rule, "episodes": n, "successes": successes,
        "SR": 100.0 * successes / n, "SR_low": 100.0 * low, "SR_high": 100.0 * high,
        "OS": 100.0 * sum(e["oracle_success"] for e in episodes) / n,
        "NE": finite_mean("distance_to_goal"), "oracle_NE": finite_mean("oracle_navigation_error"),
        "SPL": finite_mean("spl", 100.0),
        "non_finite": sum(not math.isfinite(e["distance_to_goal"]) for e in episodes),
        "steps": sum(e["steps"] for e in episodes) / n,
        "stopped": int(sum(e["stopped"] for e in episodes)),
        "capped": int(sum(e["capped"] for e in episodes)),
        "gained": gained, "lost": lost, "sign_p": sign_test_p(gained, lost),
    }


def score_rules(records: list[dict[str, Any]], min_forwards=DEFAULT_MIN_FORWARDS,
                thresholds: tuple[float | None, ...] = (None,)) -> list[dict[str, Any]]:
    """One row per (min_forward, threshold): its `rule` (a label), SR (percent, Wilson 95%), OS,
    NE, oracle NE and SPL (means over the episodes where they are finite; `non_finite` counts those
    whose goal the env could not reach), mean steps, episodes that stopped, episodes `capped` (see `cut_metrics`),
    and the successes `gained` / `lost` against the plain argmax (min_forward 0) with their
    sign-test p. `threshold` None is the argmax."""
    if not records:
        raise ValueError("score_rules needs at least one never-stopping episode record")
    rows = []
    argmax = argmax_successes(records)
    for threshold in thresholds:
        for min_forward in min_forwards:
            if min_forward < 0:
                raise ValueError(f"score_rules: min_forward must be >= 0, got {min_forward}")
            decides = "argmax" if threshold is None else f"P(STOP) >= {threshold:g}"
            label = decides if min_forward == 0 else f"{decides}, after {min_forward} forward moves"
            episodes = [rule_metrics(r, min_forward, threshold) for r in records]
            rows.append({**rule_row(label, episodes, argmax), "min_forward": min_forward, "threshold": threshold})
    return rows


def score_goal_view(records: list[dict[str, Any]], views: list, distances, hfov_deg: float) -> list[dict[str, Any]]:
    """One row per distance d: the ceiling rule "STOP at the first call that sees the goal's landmark
    within d m" (`goal_view_call`; `views[i]` is `records[i]`'s `GoalView`), scored like
    `score_rules` rows (`max_distance` d, `hfov_deg`)."""
    if not records or len(views) != len(records):
        raise ValueError(f"score_goal_view needs one GoalView per record, got {len(views)} for {len(records)}")
    argmax = argmax_successes(records)
    rows = []
    for d in distances:
        episodes = [cut_metrics(r, goal_view_call(r, v, d, hfov_deg)) for r, v in zip(records, views, strict=True)]
        rows.append({**rule_row(f"ceiling: sees the goal landmark within {d:g} m", episodes, argmax),
                     "max_distance": d, "hfov_deg": hfov_deg})
    return rows


def run_houses(run_dir: str | Path, records: list[dict[str, Any]], flag: str = "--goal-view") -> list:
    """Each record's `House` in the built-in world the run of `run_dir` evaluated (a ceiling row
    needs them: `flag` names it in the error for another backend)."""
    from adageovln.envs.world.scenes import SceneStore
    from adageovln.evaluation.config import EvalConfig
    from adageovln.evaluation.world_data import ensure_world_split

    config = EvalConfig.load(Path(run_dir) / "config.json")
    if config.backend != "world":
        raise DatasetError(f"{run_dir} ran on backend {config.backend!r}: the {flag} ceiling needs the built-in "
                           f"world's houses (drop {flag})")
    store = SceneStore(ensure_world_split(config.dataset, config.split, config.data_dir, progress=False).scenes_dir)
    return [store.house(r["scene_id"]) for r in records]


def goal_views(run_dir: str | Path, records: list[dict[str, Any]]) -> tuple[list, float]:
    """Each record's `GoalView` in the built-in world the run of `run_dir` evaluated, and its
    camera's horizontal field of view (degrees)."""
    from adageovln.constants import DEFAULT_CAMERA_PRESET
    from adageovln.envs.base import camera_preset
    from adageovln.envs.world.goal_view import GoalView
    from adageovln.evaluation.config import EvalConfig

    config = EvalConfig.load(Path(run_dir) / "config.json")
    views = [GoalView(house, r["goal"]) for house, r in zip(run_houses(run_dir, records), records, strict=True)]
    presets = {r.get("preset", config.camera_preset or DEFAULT_CAMERA_PRESET) for r in records}
    if len(presets) != 1:
        raise DatasetError(f"{run_dir}: episodes ran with several cameras {sorted(presets)}")
    return views, camera_preset(presets.pop()).hfov_deg


def markdown(rows: list[dict[str, Any]]) -> str:
    def shown(value, digits: int) -> str:
        return "n/a" if value is None else f"{value:.{digits}f}"

    lines = ["| rule | SR (Wilson 95%) | OS | NE | oracle NE | SPL | steps | stopped | capped "
             "| vs argmax: gained / lost (sign p) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['rule']} | {r['SR']:.1f} ({r['SR_low']:.1f}-{r['SR_high']:.1f}) | "
                     f"{r['OS']:.1f} | {shown(r['NE'], 2)} | {shown(r['oracle_NE'], 2)} | {shown(r['SPL'], 1)} | "
                     f"{r['steps']:.1f} | "
                     f"{r['stopped']}/{r['episodes']} | {r['capped']} | {r['gained']} / {r['lost']} ({r['sign_p']:.3f}) |")
    return "\n".join(lines)
