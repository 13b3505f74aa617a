"""VLN-CE metrics over episodes: aggregation (finite values only) and offline recomputation.

The per-episode formulas and the live measures an env updates live beside the envs
(`adageovln.envs.measures`); this module averages them and recomputes them from saved
trajectory records (one JSON object per episode and line, `EpisodeMeasures.record`). Non-finite values (an unreachable goal gives NE = inf and SPL = nan, as in habitat) are counted
separately by `aggregate`, never averaged in.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from adageovln.data.jsonl import read_jsonl
from adageovln.envs.measures import METRIC_KEYS, MetricsConfig, episode_metrics
from adageovln.errors import DatasetError, DatasetNotFound


def aggregate(records: Iterable[dict[str, float]], keys: Iterable[str] = METRIC_KEYS) -> dict[str, Any]:
    """Mean of every metric over episodes, over finite values only; non-finite values are counted.

    Returns {"episodes": N, "mean": {key: mean or None}, "finite": {key: n}, "non_finite": {key: n}}.
    """
    records = list(records)
    means, finite, non_finite = {}, {}, {}
    for key in keys:
        values = np.array([r[key] for r in records if key in r], dtype=np.float64)
        if len(values) == 0:
            continue
        ok = np.isfinite(values)
        finite[key] = int(ok.sum())
        non_finite[key] = int((~ok).sum())
        means[key] = float(values[ok].mean()) if ok.any() else None
    return {"episodes": len(records), "mean": means, "finite": finite, "non_finite": non_finite}


RATE_KEYS = ("success", "oracle_success")  # 0/1 per episode: their mean is a binomial proportion
Z_95 = 1.959963984540054  # two-sided 95% normal quantile


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval (fractions in [0, 1]) of a proportion of `successes` in `trials`."""
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval needs 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    p = successes / trials
    shrink = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / shrink
    half = z * math.sqrt(p * (1.0 - p) / trials + z * z / (4 * trials * trials)) / shrink
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_intervals(records: Iterable[dict[str, float]], keys: Iterable[str] = RATE_KEYS) -> dict[str, dict[str, Any]]:
    """Wilson 95% interval of each 0/1 metric (SR, OS) over the episodes that have it.

    Returns {key: {"successes": k, "episodes": n, "low": fraction, "high": fraction}}; a key no
    episode has is left out.
    """
    records = list(records)
    out = {}
    for key in keys:
        values = [r[key] for r in records if key in r and math.isfinite(r[key])]
        if not values:
            continue
        successes = sum(1 for v in values if v >= 0.5)
        low, high = wilson_interval(successes, len(values))
        out[key] = {"successes": successes, "episodes": len(values), "low": low, "high": high}
    return out


def metrics_from_record(record: dict[str, Any], gt_locations=None, config: MetricsConfig | None = None) -> dict[str, float]:
    """Recompute one episode's metrics from a saved trajectory record (None distances = unreachable)."""
    eid = record.get("episode_id", "?")
    for key in ("positions", "distance_to_goal"):
        if key not in record:
            raise DatasetError(f"trajectory record of episode {eid!r} lacks field {key!r}")
    positions, dist = record["positions"], record["distance_to_goal"]
    if not isinstance(positions, list) or not positions or not all(
            isinstance(p, list) and len(p) == 3 and all(_finite_number(v) for v in p) for p in positions):
        raise DatasetError(f"trajectory record of episode {eid!r}: 'positions' must be a non-empty list of [x, y, z] "
                           "of finite numbers")
    if not isinstance(dist, list) or not all(v is None or _finite_number(v) or v == math.inf for v in dist):
        raise DatasetError(f"trajectory record of episode {eid!r}: 'distance_to_goal' must be a list of numbers "
                           "(null or Infinity where unreachable), not NaN")
    dist = [math.inf if v is None else float(v) for v in dist]
    if len(dist) != len(positions):
        raise DatasetError(f"trajectory record of episode {eid!r}: {len(positions)} positions but {len(dist)} distances")
    if "stop" in record:
        stop = bool(record["stop"])
    elif record.get("actions"):
        stop = int(record["actions"][-1]) == 0
    else:
        raise DatasetError(f"trajectory record of episode {eid!r} needs 'stop' or 'actions'")
    return episode_metrics(positions, dist, stop, gt_locations, config)


def _finite_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def recompute(trajectories: str | Path, gt_file: str | Path | None = None,
              config: MetricsConfig | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Recompute every metric from a .jsonl of trajectory records and (optionally) a gt file.

    Returns (per-episode metric dicts with their episode_id, aggregate summary).
    """
    from adageovln.data.episodes import load_gt

    gt = load_gt(gt_file) if gt_file is not None else None
    per_episode = []
    path = Path(trajectories)
    if not path.is_file():
        raise DatasetNotFound(f"{path}: trajectory file not found; pass --trajectories FILE.jsonl (one record per line)")
    for line_no, record in read_jsonl(path):
        eid = str(record.get("episode_id"))
        gt_loc = None
        if gt is not None:
            if eid not in gt:
                raise DatasetError(f"{path}:{line_no}: episode {eid!r} is not in gt file {gt_file}; "
                                   "pass the gt file of the split the trajectories were run on")
            gt_loc = gt[eid].locations
        try:
            per_episode.append({"episode_id": eid, **metrics_from_record(record, gt_loc, config)})
        except DatasetError as exc:
            raise DatasetError(f"{path}:{line_no}: {exc}") from None
    if not per_episode:
        raise DatasetError(f"{path} holds no trajectory records; pass a .jsonl with one record per episode")
    summary = aggregate(per_episode)
    summary["config"] = {"success_distance": (config or MetricsConfig()).success_distance,
                         "exact_dtw": (config or MetricsConfig()).exact_dtw,
                         "dtw_radius": (config or MetricsConfig()).dtw_radius}
    return per_episode, summary
