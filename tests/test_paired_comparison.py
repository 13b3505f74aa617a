"""`adageovln compare`: episodes paired by id, exact sign test, bootstrap interval, both source kinds, errors."""

import json
import math

import numpy as np
import pytest

from adageovln.cli import main
from adageovln.evaluation.paired import bootstrap_interval, compare, load_episode_metrics, sign_test_p


def _flat(path, rows):
    path.write_text("".join(json.dumps({"episode_id": e, **m}) + "\n" for e, m in rows))
    return path


def _run_folder(path, rows):
    path.mkdir()
    lines = [json.dumps({"episode_id": e, "scene_id": "s", "metrics": m, "positions": [[0, 0, 0]]}) for e, m in rows]
    (path / "episodes.rank0of2.jsonl").write_text("\n".join(lines[::2]) + "\n")
    (path / "episodes.rank1of2.jsonl").write_text("\n".join(lines[1::2]) + "\n")
    return path


def test_sign_test_matches_the_binomial_tail():
    assert sign_test_p(0, 0) == 1.0
    assert sign_test_p(5, 0) == pytest.approx(2 / 32)
    assert sign_test_p(16, 7) == pytest.approx(2 * sum(math.comb(23, i) for i in range(16, 24)) / 2**23)
    assert sign_test_p(16, 7) == sign_test_p(7, 16)
    assert sign_test_p(3, 3) == 1.0


def test_bootstrap_interval_brackets_the_mean_and_is_seeded():
    diffs = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    low, high = bootstrap_interval(diffs, 4000, 0.9, seed=3)
    assert 1.0 <= low < diffs.mean() < high <= 10.0
    assert (low, high) == bootstrap_interval(diffs, 4000, 0.9, seed=3)
    assert bootstrap_interval(np.full(7, -0.5), 100, 0.95, seed=0) == (-0.5, -0.5)
    wide = bootstrap_interval(diffs, 4000, 0.99, seed=3)
    assert wide[0] <= low and wide[1] >= high


def test_episodes_pair_by_id_and_non_finite_pairs_leave_only_their_metric(tmp_path):
    a = {"1": {"distance_to_goal": 2.0, "success": 1.0}, "2": {"distance_to_goal": 5.0, "success": 0.0},
         "3": {"distance_to_goal": math.inf, "success": 0.0}, "9": {"distance_to_goal": 1.0, "success": 1.0}}
    b = {"3": {"distance_to_goal": 4.0, "success": 1.0}, "2": {"distance_to_goal": 5.0, "success": 0.0},
         "1": {"distance_to_goal": 6.0, "success": 0.0}}
    result = compare(a, b, metrics=("distance_to_goal", "success"), resamples=200)
    assert (result["episodes"], result["only_a"], result["only_b"]) == (3, 1, 0)
    ne, sr = result["metrics"]
    # NE: episode 3 is inf in A, so only 1 and 2 pair: A better on 1 (lower), a tie on 2
    assert (ne["episodes"], ne["non_finite"]) == (2, 1)
    assert (ne["mean_a"], ne["mean_b"], ne["diff"]) == (3.5, 5.5, -2.0)
    assert (ne["better_a"], ne["ties"], ne["better_b"]) == (1, 1, 0)
    # SR keeps all three: A succeeds on 1, B on 3 (higher is better)
    assert (sr["episodes"], sr["better_a"], sr["ties"], sr["better_b"]) == (3, 1, 1, 1)
    assert sr["diff"] == pytest.approx(0.0) and sr["sign_p"] == 1.0


def test_a_run_folder_and_a_rollouts_file_read_the_same(tmp_path):
    rows = [(str(i), {"distance_to_goal": 1.0 + i, "success": float(i % 2), "spl": 0.1 * i, "oracle_success": 1.0,
                      "ndtw": 0.5, "sdtw": 0.0, "oracle_navigation_error": 0.5 * i, "steps": 10.0}) for i in range(5)]
    folder = load_episode_metrics(_run_folder(tmp_path / "run", rows))
    flat = load_episode_metrics(_flat(tmp_path / "r.jsonl", rows))
    assert folder == flat and len(flat) == 5 and "steps" not in flat["0"]
    worse = [(e, {**m, "distance_to_goal": m["distance_to_goal"] + 1.5}) for e, m in rows[::-1]]
    out = tmp_path / "cmp.json"
    assert main(["compare", str(tmp_path / "run"), str(_flat(tmp_path / "w.jsonl", worse)), "--out", str(out),
                 "--resamples", "300"]) == 0
    saved = json.loads(out.read_text())
    ne = next(r for r in saved["metrics"] if r["metric"] == "distance_to_goal")
    assert ne["diff"] == pytest.approx(-1.5) and (ne["ci_low"], ne["ci_high"]) == pytest.approx((-1.5, -1.5))
    assert (ne["better_a"], ne["better_b"]) == (5, 0) and ne["sign_p"] == pytest.approx(2 / 32)


def test_bad_sources_get_one_clear_error(tmp_path, capsys):
    good = _flat(tmp_path / "a.jsonl", [("1", {"distance_to_goal": 1.0})])
    other = _flat(tmp_path / "b.jsonl", [("2", {"distance_to_goal": 1.0})])
    assert main(["compare", str(good), str(other)]) == 2
    assert "share no episode id" in capsys.readouterr().err
    assert main(["compare", str(good), str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["compare", str(tmp_path / "empty"), str(good)]) == 2
    assert "no episodes.rank" in capsys.readouterr().err
    twice = _flat(tmp_path / "t.jsonl", [("1", {"distance_to_goal": 1.0}), ("1", {"distance_to_goal": 2.0})])
    with pytest.raises(ValueError, match="appears twice"):
        load_episode_metrics(twice)
    with pytest.raises(ValueError, match="cannot be compared"):
        compare(load_episode_metrics(good), load_episode_metrics(good), metrics=("steps",))
