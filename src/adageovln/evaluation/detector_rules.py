"""Score the goal-detector STOP rule exactly from a never-stopping run of the built-in world.

The rule (`eval --stop-at-goal-detector DETECTOR --detector-threshold t --detector-calls N`, the
Agent's `goal_detector`) reads only the call's frame and the instruction, so, as the other rules
of `evaluation.stop_rules`, it walks the never-stopping walk up to the first call at which it
fires. The frames are not in the records; they are rendered again from each call's recorded pose
in the run's houses with the run's camera (the simulator renders a pose the same way every time).

- `call_frames(run_dir, records)` yields, per record, the RGB frame of each call (uint8 [H, W, 3]).
- `detector_probabilities(run_dir, records, detector)` -> per record the detector's P(goal phrase)
  at each call (None for an instruction without a stop landmark), the same numbers the Agent
  records as `goal_detector_p`.
- `cached_probabilities(run_dir, records, detector_dir, cache_file)`: the same, kept in (and read
  back from) a JSON file keyed by the run, its episodes and the detector's weights digest.
- `score_goal_detector(records, probabilities, thresholds, calls)` -> one `stop_rules` row per
  (threshold, calls).

Tune the threshold and calls on one split (val_seen, training paths), report them on another.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from adageovln.errors import DatasetError
from adageovln.evaluation.stop_rules import argmax_successes, cut_metrics, rule_row, run_houses
from adageovln.policy.goal_detector import first_firing_call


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
                           batch: int = 64) -> list[list[float] | None]:
    """Per record, P(the instruction's goal phrase in view) at each call (`GoalDetector`), or None
    where the instruction names no stop landmark (the rule never fires there)."""
    import torch

    out: list[list[float] | None] = []
    detector.eval()
    for record, frames in zip(records, call_frames(run_dir, records), strict=True):
        phrase = detector.goal_phrase(record["instruction"])
        if phrase is None:
            out.append(None)
            continue
        column, probs = detector.index[phrase], []
        with torch.no_grad():
            for start in range(0, len(frames), batch):
                logits = detector(np.stack(frames[start : start + batch]))
                probs += torch.sigmoid(logits[:, column]).tolist()
        out.append(probs)
    return out


def cached_probabilities(run_dir: str | Path, records: list[dict[str, Any]], detector_dir: str | Path,
                         cache_file: str | Path | None = None) -> list[list[float] | None]:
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


def score_goal_detector(records: list[dict[str, Any]], probabilities: list[list[float] | None],
                        thresholds=(0.5,), calls=(2,)) -> list[dict[str, Any]]:
    """One row per (threshold, calls): STOP at the first call at which the last `calls`
    probabilities reached `threshold`, scored like `stop_rules.score_rules` rows."""
    if not records or len(probabilities) != len(records):
        raise ValueError(f"score_goal_detector needs one probability list per record, got {len(probabilities)} for "
                         f"{len(records)}")
    argmax = argmax_successes(records)
    rows = []
    for n in calls:
        for t in thresholds:
            episodes = [cut_metrics(r, None if p is None else first_firing_call(p, t, n))
                        for r, p in zip(records, probabilities, strict=True)]
            rows.append({**rule_row(f"goal detector: P >= {t:g} at {n} calls in a row", episodes, argmax),
                         "detector_threshold": t, "detector_calls": n})
    return rows
