"""VLN-CE navigation metrics of one episode, computed exactly as habitat-lab / VLN-CE compute them,
and the live measures an env updates after every step (`EpisodeMeasures`).

Definitions (habitat-lab `tasks/nav/nav.py`, VLN-CE `habitat_extensions/measures.py`):
- distance_to_goal (NE): geodesic distance from the final position to the goal.
- success: 1 if STOP was called and NE < success_distance (3.0 m, strict); a timeout fails.
- oracle_success (OS): 1 if the geodesic distance was < success_distance at any step (start included).
- oracle_navigation_error: minimum geodesic distance to the goal over the trajectory.
- path_length (TL): sum of *euclidean* distances between consecutive positions.
- spl: success * l / max(l, p) with l the start-to-goal geodesic (distance at reset) and p = TL.
- ndtw: exp(-DTW(Q, R) / (|R| * success_distance)) with Q the agent positions deduplicated
  (a position is kept only if it differs from the previous one, so turns add nothing), R the gt
  locations, DTW by fastdtw (radius 1, VLN-CE's default) or exact DTW.
- sdtw: success * ndtw.  steps: actions taken, STOP included.
Non-finite values (an unreachable goal gives NE = inf and SPL = nan, as in habitat) are kept per
episode and counted separately by `adageovln.evaluation.metrics.aggregate`, never averaged in.

A saved trajectory record (one JSON object per episode, one per line in a .jsonl file):
  {"episode_id": str, "positions": [[x, y, z], ...] (T + 1, start first),
   "distance_to_goal": [float, ...] (T + 1), "actions": [int, ...] (T), "stop": bool}
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from adageovln.constants import STOP, SUCCESS_DISTANCE

METRIC_KEYS = ("distance_to_goal", "success", "oracle_success", "oracle_navigation_error", "spl", "path_length",
               "ndtw", "sdtw", "steps")


@dataclass
class MetricsConfig:
    success_distance: float = SUCCESS_DISTANCE
    exact_dtw: bool = False  # False: fastdtw with `dtw_radius` (VLN-CE's TASK.NDTW.FDTW=True)
    dtw_radius: int = 1


def path_length(positions: np.ndarray) -> float:
    """Sum of euclidean distances between consecutive rows of float [T+1, 3]."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def deduplicate_locations(positions: np.ndarray) -> np.ndarray:
    """Drop every position equal to the one before it (VLN-CE NDTW bookkeeping). float [K, 3]."""
    p = np.asarray(positions, dtype=np.float64)
    if len(p) == 0:
        return p.reshape(0, 3)
    keep = np.ones(len(p), dtype=bool)
    keep[1:] = np.any(p[1:] != p[:-1], axis=1)
    return p[keep]


def exact_dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Classical DTW cost between float [N, D] and [M, D] with euclidean point distance."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        raise ValueError("exact_dtw: both sequences need at least one point")
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    n, m = cost.shape
    prev = np.full(m + 1, np.inf)
    prev[0] = 0.0
    for i in range(n):
        row = np.full(m + 1, np.inf)
        diag_up = np.minimum(prev[1:], prev[:-1])  # D[i-1, j], D[i-1, j-1]
        for j in range(m):
            row[j + 1] = cost[i, j] + min(diag_up[j], row[j])
        prev = row
    return float(prev[m])


def dtw_distance(a: np.ndarray, b: np.ndarray, exact: bool = False, radius: int = 1) -> float:
    """DTW cost: fastdtw (approximate, `radius`) as VLN-CE by default, or exact DTW."""
    if exact:
        return exact_dtw(a, b)
    from fastdtw import fastdtw

    return float(fastdtw(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64), radius=radius, dist=2)[0])


def ndtw(positions: np.ndarray, gt_locations: np.ndarray, config: MetricsConfig | None = None) -> float:
    """Normalised DTW in [0, 1] between the (deduplicated) agent positions and the gt locations."""
    config = config or MetricsConfig()
    gt = np.asarray(gt_locations, dtype=np.float64)
    q = deduplicate_locations(positions)
    d = dtw_distance(q, gt, exact=config.exact_dtw, radius=config.dtw_radius)
    return float(math.exp(-d / (len(gt) * config.success_distance)))


def episode_metrics(
    positions,
    distances_to_goal,
    stop_called: bool,
    gt_locations=None,
    config: MetricsConfig | None = None,
    with_dtw: bool = True,
) -> dict[str, float]:
    """All metrics of one episode.

    positions: float [T+1, 3] agent positions, start first, one per action after it;
    distances_to_goal: float [T+1] geodesic distances at those positions (inf if unreachable);
    stop_called: whether the last action was an explicit STOP; gt_locations: float [K, 3] or None
    (then ndtw and sdtw are omitted).
    """
    config = config or MetricsConfig()
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(distances_to_goal, dtype=np.float64).reshape(-1)
    if len(p) == 0 or len(p) != len(d):
        raise ValueError(f"episode_metrics: need as many distances as positions (>= 1), got {len(p)} and {len(d)}")
    ne = float(d[-1])
    success = float(bool(stop_called) and ne < config.success_distance)
    tl = path_length(p)
    start = float(d[0])
    # habitat: success * l / max(l, p); an unreachable start (l = inf) gives nan, as upstream
    with np.errstate(invalid="ignore"):
        spl = float(np.float64(success) * start / max(start, tl)) if max(start, tl) > 0 else success
    out = {
        "distance_to_goal": ne,
        "success": success,
        "oracle_success": float(bool(np.any(d < config.success_distance))),
        "oracle_navigation_error": float(d.min()),
        "spl": float(spl),
        "path_length": tl,
        "steps": float(len(p) - 1),
    }
    if with_dtw and gt_locations is not None:
        nd = ndtw(p, gt_locations, config)
        out["ndtw"] = nd
        out["sdtw"] = success * nd
    return out


class EpisodeMeasures:
    """Live measures of a running episode (what an env reports in `info` after every step)."""

    def __init__(self, start_position, start_distance: float, gt_locations=None, config: MetricsConfig | None = None):
        self.config = config or MetricsConfig()
        self.positions = [np.asarray(start_position, dtype=np.float64).copy()]
        self.distances = [float(start_distance)]
        self.actions: list[int] = []
        self.gt_locations = gt_locations
        self.stop_called = False

    def update(self, action: int, position, distance: float) -> None:
        self.actions.append(int(action))
        self.positions.append(np.asarray(position, dtype=np.float64).copy())
        self.distances.append(float(distance))
        self.stop_called = int(action) == STOP

    def live(self) -> dict[str, float]:
        return episode_metrics(self.positions, self.distances, self.stop_called, None, self.config, with_dtw=False)

    def final(self) -> dict[str, float]:
        return episode_metrics(self.positions, self.distances, self.stop_called, self.gt_locations, self.config)

    def record(self, episode_id: str, **extra: Any) -> dict[str, Any]:
        """The saved trajectory record (see the module docstring)."""
        return {
            "episode_id": str(episode_id),
            "positions": [p.tolist() for p in self.positions],
            "distance_to_goal": [d if math.isfinite(d) else None for d in self.distances],
            "actions": list(self.actions),
            "stop": self.stop_called,
            **extra,
        }
