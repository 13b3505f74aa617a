"""Score the goal-detector STOP rule exactly from a never-stopping run of the built-in world.

The rule (`eval --stop-at-goal-detector DETECTOR --detector-threshold t --detector-calls N`, the
Agent's `goal_detector`) reads only the call's frame and the instruction, so, as the other rules
of `evaluation.stop_rules`, it walks the never-stopping walk up to the first call at which it
fires. The frames are not in the records; they are rendered again from each call's recorded pose
in the run's houses with the run's camera (the simulator renders a pose the same way every time).

- `call_frames(run_dir, records)` yields, per record, the RGB frame of each call (uint8 [H, W, 3]).
- `detector_probabilities(run_dir, records, detector)` -> per record {"phrase": P(goal phrase) at
  each call, "room": P(the goal's room type) at each call (None where the instruction names no
  room)}, or None for an instruction without a stop landmark: the numbers the Agent records as
  `goal_detector_p` and `goal_detector_room_p`.
- `cached_probabilities(run_dir, records, detector_dir, cache_file)`: the same, kept in (and read
  back from) a JSON file keyed by the run, its episodes and the detector's weights digest.
- `score_goal_detector(records, probabilities, thresholds, calls, with_rooms)` -> one `stop_rules`
  row per (threshold, calls, with_room).

Tune the threshold and calls on one split (val_seen, training paths), report them on another.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from adageovln.errors import DatasetError
from adageovln.evaluation.stop_rules import argmax_successes, cut_metrics, route_fallback_calls, rule_row, run_houses
from adageovln.policy.goal_detector import first_firing_call, goal_scores


def call_frames(run_dir: str | Path, records: list[dict[str, Any]]) -> Iterator[list[np.ndarray]]:
    """Per record, the frame the agent saw at each of its calls, rendered from the recorded poses."""
    from adageovln.constants import DEFAULT_CAMERA_PRESET
    from adageovln.envs.base import camera_preset, camera_to_world
    from adageovln.envs.world.renderer import Renderer
    from adageovln.evaluation.config import EvalConfig

    config = EvalConfig.load(Path(run_dir) / "config.json")
    houses = run_houses(run_dir, records, "--goal-detector")
    renderer = Renderer()
    try:
        for house, record in zip(houses, records, strict=True):
            if "headings" not in record:
                raise DatasetError(f"{run_dir}: episode {record['episode_id']} has no recorded headings; rerun it with "
                                   f"this version of `adageovln eval`")
            camera = camera_preset(record.get("preset", config.camera_preset or DEFAULT_CAMERA_PRESET))
            renderer.set_house(house)
            frames = []
            for step in record["agent_call_steps"]:
                pose = camera_to_world(np.asarray(record["positions"][step], dtype=np.float64),
                                       float(record["headings"][step]), camera.height)
                frames.append(renderer.render(pose, camera, with_depth=False)[0])
            yield frames
    finally:
        renderer.close()


def detector_probabilities(run_dir: str | Path, records: list[dict[str, Any]], detector,
                           batch: int = 64) -> list[dict[str, list] | None]:
    """Per record, {"phrase": P(the instruction's goal phrase in view), "room": P(the goal's room
    type) or None} at each call (`GoalDetector`), or None where the instruction names no stop
    landmark (the rule never fires there)."""
    out: list[dict[str, list] | None] = []
    for record, frames in zip(records, call_frames(run_dir, records), strict=True):
        phrase = detector.goal_phrase(record["instruction"])
        if phrase is None:
            out.append(None)
            continue
        room = detector.goal_room(record["instruction"])
        phrase_p, room_p = [], []
        for start in range(0, len(frames), batch):
            p, rooms = detector.probabilities(np.stack(frames[start : start + batch]), phrase)
            phrase_p += p.tolist()
            room_p += [None] * len(p) if room is None else rooms[:, room].tolist()
        out.append({"phrase": phrase_p, "room": room_p})
    return out


def cached_probabilities(run_dir: str | Path, records: list[dict[str, Any]], detector_dir: str | Path,
                         cache_file: str | Path | None = None) -> list[dict[str, list] | None]:
    """`detector_probabilities` of the detector in `detector_dir`, read from `cache_file` when it
    holds them for the same run, episodes and detector weights, else computed (and written there)."""
    import hashlib
    import json

    from adageovln.policy.goal_detector import WEIGHTS_FILE, GoalDetector

    detector = GoalDetector.load(detector_dir)
    key = {"run": str(Path(run_dir).resolve()), "episodes": [str(r["episode_id"]) for r in records],
           "detector_sha256": hashlib.sha256((Path(detector_dir) / WEIGHTS_FILE).read_bytes()).hexdigest()}
    cache = Path(cache_file) if cache_file else None
    if cache is not None and cache.is_file():
        held = json.loads(cache.read_text())
        if held.get("key") == key:
            return held["probabilities"]
    probabilities = detector_probabilities(run_dir, records, detector)
    if cache is not None:
        cache.write_text(json.dumps({"key": key, "probabilities": probabilities}) + "\n")
    return probabilities


def detector_call(probabilities: dict[str, list] | None, threshold: float, calls: int, with_room: bool) -> int | None:
    """The call at which the rule fires on one record's `detector_probabilities`, or None."""
    if probabilities is None:
        return None
    return first_firing_call(goal_scores(probabilities["phrase"], probabilities["room"], with_room), threshold, calls)


def score_goal_detector(records: list[dict[str, Any]], probabilities: list[dict[str, list] | None],
                        thresholds=(0.5,), calls=(2,), with_rooms=(True,), route_model=None,
                        route_factor: float | None = None) -> list[dict[str, Any]]:
    """One row per (with_room, calls, threshold): STOP at the first call at which the last
    `calls` scores reached `threshold` (`detector_call`), or, with `route_factor`, at the
    route-distance STOP at that multiple of `route_model`'s prediction if it comes first (the
    Agent runs both rules so); scored like `stop_rules.score_rules` rows."""
    if not records or len(probabilities) != len(records):
        raise ValueError(f"score_goal_detector needs one probability list per record, got {len(probabilities)} for "
                         f"{len(records)}")
    if route_factor is not None and route_model is None:
        raise ValueError("score_goal_detector: a route_factor needs a route-distance model")
    argmax = argmax_successes(records)
    fallback = route_fallback_calls(records, route_model, route_factor)
    rows = []
    for with_room in with_rooms:
        for n in calls:
            for t in thresholds:
                episodes = []
                for r, p, f in zip(records, probabilities, fallback, strict=True):
                    hits = [c for c in (detector_call(p, t, n, with_room), f) if c is not None]
                    episodes.append(cut_metrics(r, min(hits) if hits else None))
                name = f"goal detector{' x room' if with_room else ''}: score >= {t:g} at {n} calls in a row" + \
                    (f"; or at {route_factor:g} x the predicted {route_model.target.replace('_', ' ')}"
                     if route_factor else "")
                rows.append({**rule_row(name, episodes, argmax), "detector_threshold": t, "detector_calls": n,
                             "detector_with_room": with_room, "route_factor": route_factor})
    return rows
