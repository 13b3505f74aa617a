"""VLN-CE metrics against hand-computed values on constructed paths."""

import json
import math

import numpy as np
import pytest

from adageovln.data.episodes import GroundTruth, write_gt
from adageovln.envs.measures import (
    EpisodeMeasures,
    MetricsConfig,
    deduplicate_locations,
    dtw_distance,
    episode_metrics,
    exact_dtw,
    ndtw,
)
from adageovln.errors import DatasetError
from adageovln.evaluation.metrics import aggregate, metrics_from_record, rate_intervals, recompute, wilson_interval
from adageovln.evaluation.tables import interval_line

LINE = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]


def test_straight_run_with_stop_is_perfect():
    m = episode_metrics(LINE, [2.0, 1.0, 0.0], stop_called=True, gt_locations=LINE)
    assert m["distance_to_goal"] == 0.0
    assert m["success"] == 1.0 and m["oracle_success"] == 1.0
    assert m["path_length"] == pytest.approx(2.0)
    assert m["spl"] == pytest.approx(1.0)
    assert m["ndtw"] == pytest.approx(1.0) and m["sdtw"] == pytest.approx(1.0)
    assert m["steps"] == 2.0


def test_timeout_without_stop_fails_but_keeps_oracle_success():
    m = episode_metrics(LINE, [2.0, 1.0, 0.0], stop_called=False, gt_locations=LINE)
    assert m["success"] == 0.0 and m["spl"] == 0.0 and m["sdtw"] == 0.0
    assert m["oracle_success"] == 1.0
    assert m["ndtw"] == pytest.approx(1.0)


def test_success_threshold_is_strict():
    at = episode_metrics([[0, 0, 0], [1, 0, 0]], [4.0, 3.0], stop_called=True)
    below = episode_metrics([[0, 0, 0], [1, 0, 0]], [4.0, 2.999], stop_called=True)
    assert at["success"] == 0.0 and at["oracle_success"] == 0.0 and at["distance_to_goal"] == 3.0
    assert below["success"] == 1.0 and below["oracle_success"] == 1.0


def test_spl_uses_euclidean_path_length_and_start_geodesic():
    # a detour: 4 m walked for a 2 m geodesic -> SPL 0.5; TL is euclidean, whatever the geodesic says
    pos = [[0, 0, 0], [0, 0, 1], [1, 0, 1], [2, 0, 1], [2, 0, 0]]
    m = episode_metrics(pos, [2.0, 2.5, 1.8, 1.0, 0.0], stop_called=True)
    assert m["path_length"] == pytest.approx(4.0)
    assert m["spl"] == pytest.approx(0.5)
    assert m["oracle_navigation_error"] == 0.0


def test_oracle_navigation_error_is_the_minimum_distance():
    m = episode_metrics([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [5.0, 2.0, 4.0], stop_called=True)
    assert m["oracle_navigation_error"] == 2.0 and m["oracle_success"] == 1.0
    assert m["success"] == 0.0 and m["distance_to_goal"] == 4.0


def test_turn_steps_are_deduplicated_for_ndtw():
    # the agent turns in place twice at (0,0,1): duplicates must not add DTW cost
    q = [[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 1]]
    r = [[0, 0, 0], [1, 0, 0]]
    assert deduplicate_locations(q).tolist() == [[0, 0, 1], [1, 0, 1]]
    # deduplicated DTW = 1 + 1 (diagonal); without deduplication every copy costs 1: 4
    assert exact_dtw(np.array(q), np.array(r)) == pytest.approx(4.0)
    assert ndtw(q, r) == pytest.approx(math.exp(-2.0 / (2 * 3.0)))
    assert ndtw(q, r, MetricsConfig(exact_dtw=True)) == pytest.approx(math.exp(-2.0 / (2 * 3.0)))


def test_exact_dtw_hand_value():
    q = np.array([[0, 0, 0], [1, 0, 0]], dtype=float)
    r = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)
    # D = [[0, 1, 3], [1, 0, 1]] -> 1
    assert exact_dtw(q, r) == pytest.approx(1.0)
    assert ndtw(q, r) == pytest.approx(math.exp(-1.0 / 9.0))


def test_fastdtw_matches_exact_when_radius_covers_everything_and_is_approximate_otherwise():
    rng = np.random.default_rng(3)
    a, b = rng.random((40, 3)), rng.random((30, 3))
    assert dtw_distance(a, b, exact=False, radius=100) == pytest.approx(exact_dtw(a, b))
    approx = dtw_distance(a, b, exact=False, radius=1)
    assert approx >= exact_dtw(a, b) - 1e-9  # fastdtw never finds a cheaper warp than the optimum


def test_unreachable_goal_gives_non_finite_values_that_aggregate_counts_separately():
    bad = episode_metrics([[0, 0, 0], [1, 0, 0]], [math.inf, math.inf], stop_called=True)
    assert bad["distance_to_goal"] == math.inf and bad["success"] == 0.0 and bad["oracle_success"] == 0.0
    assert math.isnan(bad["spl"])  # 0 * inf / inf, as habitat computes it
    good = episode_metrics(LINE, [2.0, 1.0, 0.0], stop_called=True)
    summary = aggregate([good, bad])
    assert summary["episodes"] == 2
    assert summary["mean"]["distance_to_goal"] == 0.0 and summary["non_finite"]["distance_to_goal"] == 1
    assert summary["mean"]["spl"] == 1.0 and summary["non_finite"]["spl"] == 1
    assert summary["mean"]["success"] == 0.5 and summary["non_finite"]["success"] == 0


def test_live_measures_and_record_recompute(tmp_path):
    tracker = EpisodeMeasures([0, 0, 0], 2.0, gt_locations=LINE)
    for action, pos, d in ((2, [0, 0, 0], 2.0), (1, [1, 0, 0], 1.0), (1, [2, 0, 0], 0.0), (0, [2, 0, 0], 0.0)):
        tracker.update(action, pos, d)
    assert tracker.live()["steps"] == 4.0 and "ndtw" not in tracker.live()
    final = tracker.final()
    assert final["success"] == 1.0 and final["ndtw"] == pytest.approx(1.0)
    record = tracker.record("7")
    assert metrics_from_record(record, LINE) == final
    traj = tmp_path / "traj.jsonl"
    traj.write_text(json.dumps(record) + "\n")
    write_gt(tmp_path / "gt.json.gz", {"7": GroundTruth([tuple(p) for p in LINE], [1, 1, 0], 2)})
    episodes, summary = recompute(traj, tmp_path / "gt.json.gz")
    assert episodes[0]["episode_id"] == "7" and episodes[0]["ndtw"] == pytest.approx(1.0)
    assert summary["mean"]["spl"] == pytest.approx(1.0)


def test_record_with_unreachable_distances_round_trips_as_inf():
    tracker = EpisodeMeasures([0, 0, 0], math.inf)
    tracker.update(1, [0.25, 0, 0], math.inf)
    record = json.loads(json.dumps(tracker.record("1")))
    assert record["distance_to_goal"] == [None, None]
    m = metrics_from_record(record)
    assert m["distance_to_goal"] == math.inf and m["success"] == 0.0


def test_recompute_errors_name_the_problem(tmp_path):
    traj = tmp_path / "t.jsonl"
    traj.write_text(json.dumps({"episode_id": "1", "positions": [[0, 0, 0]]}) + "\n")
    with pytest.raises(ValueError, match="distance_to_goal"):
        recompute(traj)
    traj.write_text(json.dumps({"episode_id": "9", "positions": [[0, 0, 0]], "distance_to_goal": [1.0], "stop": True}) + "\n")
    write_gt(tmp_path / "gt.json.gz", {"1": GroundTruth([(0, 0, 0)], [0], 0)})
    with pytest.raises(DatasetError, match="'9'"):
        recompute(traj, tmp_path / "gt.json.gz")


def test_wilson_interval_matches_the_closed_form_and_stays_in_bounds():
    low, high = wilson_interval(12, 100)  # the figure quoted for a 12-of-100 SR in docs/training.md
    assert (round(100 * low, 1), round(100 * high, 1)) == (7.0, 19.8)
    assert wilson_interval(0, 40)[0] == 0.0 and 0.08 < wilson_interval(0, 40)[1] < 0.09
    assert wilson_interval(40, 40)[1] == 1.0
    low, high = wilson_interval(30, 100)
    assert low < 0.30 < high and abs((low + high) / 2 - 0.30) < 0.01  # shrunk toward 1/2 only a little
    for bad in ((5, 4), (-1, 4), (0, 0)):
        with pytest.raises(ValueError, match="successes <= trials"):
            wilson_interval(*bad)


def test_rate_intervals_count_the_successes_of_every_episode():
    records = [{"success": 1.0, "oracle_success": 1.0}, {"success": 0.0, "oracle_success": 1.0},
               {"success": 0.0, "oracle_success": 0.0}, {"success": 0.0}]
    out = rate_intervals(records)
    assert (out["success"]["successes"], out["success"]["episodes"]) == (1, 4)
    assert (out["oracle_success"]["successes"], out["oracle_success"]["episodes"]) == (2, 3)
    assert out["success"]["low"] < 0.25 < out["success"]["high"]
    assert rate_intervals([{"spl": 0.5}]) == {}
    line = interval_line(out)
    assert line.startswith("Wilson 95% intervals: SR 25.0 (") and "1 of 4); OS 66.7 (" in line
