"""The static HTML report in headless Chromium: it loads, shows the summary's numbers, and renders."""

from __future__ import annotations

import html
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from eval_support import eval_config

from adageovln.evaluation.outcomes import outcome_counts, stop_turns
from adageovln.evaluation.report import _outcome_table, format_number, write_report
from adageovln.evaluation.results import read_records
from adageovln.evaluation.runner import Shard, run_eval
from adageovln.evaluation.tables import METRIC_COLUMNS

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        message = "Debian's chromium is not installed (apt-get install -y chromium)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message)
        pytest.skip(message)
    return exe


@pytest.fixture(scope="module")
def report(tiny_checkpoint, tiny_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("report_run") / "run"
    summary = run_eval(eval_config(tiny_checkpoint, tiny_world, out, num_episodes=2, max_steps=6), shard=Shard(0, 1))
    return summary, write_report(out)


def _browser(tmp_path, *args) -> subprocess.CompletedProcess:
    profile = tmp_path / "chromium-profile"
    profile.mkdir(exist_ok=True)
    return subprocess.run([_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                          capture_output=True, text=True, timeout=90, check=False)


def test_page_shows_the_summary_numbers(report, tmp_path):
    summary, index = report
    dom = _browser(tmp_path, "--dump-dom", index.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    page = dom.stdout
    assert "<h1>AdaGeoVLN evaluation" in page and "Episode views" in page
    shown = dict(re.findall(r'<span data-key="([^"]+)">([^<]*)</span>', page))
    scale = {k: (s, d) for k, _, s, d in METRIC_COLUMNS}
    checked = 0
    for key, (s, d) in scale.items():
        if key in summary["metrics"]["mean"]:
            value = summary["metrics"]["mean"][key]
            assert shown[f"metrics.mean.{key}"] == format_number(None if value is None else value * s, d)
            checked += 1
    for name, block in summary["memory"].items():
        for stat in ("mean", "peak"):
            assert shown[f"memory.{name}.{stat}"] == format_number(block[stat], 2)
            checked += 1
    for part, value in summary["latency_ms"].items():
        assert shown[f"latency_ms.{part}"] == format_number(value, 1)
    assert shown["episodes"] == str(summary["episodes"]) == "2"
    assert {k: int(shown[f"outcomes.{k}"]) for k in summary["outcomes"]} == summary["outcomes"]
    assert f"data-key=\"config_hash\">{summary['config_hash']}<" in page.replace("'", '"')
    assert checked >= 12
    viewed = [r for r in read_records(index.parent.parent / "episodes.jsonl") if "view" in r]
    assert len(viewed) == 1
    assert f'data-episode-instruction="{viewed[0]["episode_id"]}">{html.escape(viewed[0]["instruction"], quote=False)}<' in page
    assert "top-down map" in page and "frames and actions" in page
    assert page.count("<figure><img src=\"episodes/") == viewed[0]["steps"] + 3  # frames + map, memory, KV plots


def test_screenshot_is_not_blank(report, tmp_path):
    from PIL import Image

    _, index = report
    shot = tmp_path / "page.png"
    done = _browser(tmp_path, "--window-size=1280,1800", f"--screenshot={shot}", index.as_uri())
    assert done.returncode == 0 and shot.is_file() and shot.stat().st_size > 10_000, done.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("RGB"), dtype=np.float32)
    assert pixels.shape[:2] == (1800, 1280)
    assert pixels.std() > 10  # text, tables, maps and frames: far from a uniform page
    assert len(np.unique(pixels.reshape(-1, 3)[::97], axis=0)) > 50


def test_the_outcome_section_shows_where_a_dialogue_policy_stopped():
    records = [{"metrics": {"success": 0.0, "oracle_success": 0.0}, "stop": True, "agent_call_steps": list(range(calls))}
               for calls in (17, 17, 5)]
    summary = {"outcomes": outcome_counts(records), "stop_turns": stop_turns(records, 16)}
    section = _outcome_table(summary, records)
    assert "16-turn dialogue window: 0:2 4:1; at turn 0 (re-prefill) 2 of 3 (67%, 6% if spread evenly)" in section
    assert "dialogue window" not in _outcome_table({"outcomes": summary["outcomes"]}, records)  # a per-step run


def test_the_outcome_section_says_how_far_the_false_stops_came():
    records = [{"metrics": {"success": 0.0, "oracle_success": 0.0, "path_length": walked}, "stop": True, "steps": 2,
                "distance_to_goal": [8.0, 7.5, end]} for walked, end in ((0.5, 7.5), (1.0, 7.0), (1.5, 6.5))]
    section = _outcome_table({"outcomes": outcome_counts(records)}, records)
    assert "false STOPs (3 episodes, medians): STOP at step 2 after 1.00 m walked" in section
    assert "(gain +1.00 m)" in section
    assert "Wilson 95% intervals: SR 0.0 (0.0-56.1, 0 of 3); OS 0.0 (0.0-56.1, 0 of 3)" in section
