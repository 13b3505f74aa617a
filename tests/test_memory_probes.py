"""Memory probes, the frames-held view, the eval flags and the summary tables (no episodes run)."""

from __future__ import annotations

import pytest
import torch

from adageovln.cli import build_parser
from adageovln.cli.evaluation import config_from_args
from adageovln.evaluation.config import EvalConfig
from adageovln.evaluation.memory_probes import MemoryProbe, live_tensor_bytes
from adageovln.evaluation.results import summarize
from adageovln.evaluation.runner import frames_held
from adageovln.evaluation.tables import format_metric, run_report
from adageovln.memory import KVMemory, TokenLayout


def test_live_tensor_bytes_sees_a_new_tensor_once_per_storage():
    before = live_tensor_bytes()
    big = torch.zeros(2_000_000, dtype=torch.float32)  # 8 MB
    views = [big[:10], big.view(1000, 2000)]  # views share the storage: counted once
    after = live_tensor_bytes()
    assert 8_000_000 <= after - before < 8_500_000
    del big, views


def test_cpu_probe_labels_and_sampling():
    probe = MemoryProbe(torch.device("cpu"), sample_every=3)
    probe.start_episode()
    for step in range(7):
        probe.sample(step)
    probe.sample(7, last=True)
    summary = probe.summary()
    assert set(summary) == {"cpu_rss", "cpu_live_tensors"}
    assert summary["cpu_rss"]["samples"] == 8 and summary["cpu_live_tensors"]["samples"] == 4  # steps 0, 3, 6 + last
    assert summary["cpu_rss"]["peak"] >= summary["cpu_rss"]["mean"] > 0


def test_frames_held_is_the_retained_fraction_per_frame():
    layout = TokenLayout(num_special=1, grid_h=1, grid_w=3)  # 4 tokens per frame
    memory = KVMemory(layout, num_layers=2, num_heads=2, head_dim=2, dtype=torch.float32)
    for f in range(3):
        for layer in memory.layers:
            layer.append(torch.zeros(2, 4, 2), torch.zeros(2, 4, 2), layout.frame_ids(f))
    memory.frames_seen = 3
    assert frames_held(memory, 3) == [1.0, 1.0, 1.0]
    keep = layout.frame_of(memory.layers[0].ids) != 1  # layer 0 drops frame 1 everywhere
    memory.layers[0].retain(keep)
    mask = torch.ones_like(memory.layers[1].ids, dtype=torch.bool)
    mask[0, :2] = False  # layer 1: head 0 drops 2 tokens of frame 0, head 1 two of frame 2
    mask[1, 8:10] = False
    memory.layers[1].retain(mask)
    assert frames_held(memory, 3) == [pytest.approx(14 / 16), 0.5, pytest.approx(14 / 16)]
    assert frames_held(None, 2) == [0.0, 0.0]


def test_eval_flags_override_the_config_and_name_the_run():
    args = build_parser().parse_args(["eval"])
    config, resume = config_from_args(args)
    assert config.output_dir == "runs/main" and resume and config.config_hash() == EvalConfig().config_hash()
    args = build_parser().parse_args(["eval", "--retention", "ghost", "--budget", "1.2M", "--num-episodes", "all",
                                      "--force-stop-at", "400", "--device", "cpu"])
    config, resume = config_from_args(args)
    assert (config.retention, config.budget, config.num_episodes, config.force_stop_at) == ("ghost", "1.2M", None, 400)
    assert config.output_dir.startswith("runs/r2r-val_unseen-ghost-small-") and resume
    args = build_parser().parse_args(["eval", "--budget", "5000", "--out", "runs/z"])
    config, resume = config_from_args(args)
    assert config.budget == 5000 and config.output_dir == "runs/z" and not resume
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", "--num-episodes", "0"])


def test_the_main_job_leaves_a_runs_main_of_another_evaluation_alone(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "main").mkdir(parents=True)
    EvalConfig(num_episodes=10, output_dir="runs/main").save(tmp_path / "runs" / "main" / "config.json")  # an older default
    config, resume = config_from_args(build_parser().parse_args(["eval"]))
    assert config.output_dir == f"runs/main-{EvalConfig().config_hash()[:8]}" and resume
    EvalConfig(output_dir="runs/main").save(tmp_path / "runs" / "main" / "config.json")  # the same evaluation: resumed
    assert config_from_args(build_parser().parse_args(["eval"]))[0].output_dir == "runs/main"
    (tmp_path / "runs" / "main" / "config.json").write_text('{"checkpoint": "moved/away"}')  # its checkpoint is gone
    assert config_from_args(build_parser().parse_args(["eval"]))[0].output_dir.startswith("runs/main-")


def _record(eid, success, ne, kv):
    return {"episode_id": eid, "metrics": {"success": success, "spl": success * 0.8, "distance_to_goal": ne,
                                           "oracle_success": 1.0, "steps": 3.0},
            "kv_bytes": kv, "latency_s": {"gfm": [0.01] * len(kv), "retention": [0.0] * len(kv), "vlm": [0.02] * len(kv),
                                          "env": [0.001] * 3},
            "memory": {"cpu_rss": {"mean": 2e6, "peak": 3e6, "samples": len(kv)}}, "steps": 3, "wall_s": 1.0,
            "stop": success > 0, "forced_stop": False}


def test_summary_counts_non_finite_and_weights_memory_by_step():
    records = [_record("1", 1.0, 1.0, [1_000_000, 3_000_000]), _record("2", 0.0, float("inf"), [2_000_000] * 4)]
    s = summarize(records)
    assert s["metrics"]["mean"]["distance_to_goal"] == 1.0 and s["metrics"]["non_finite"]["distance_to_goal"] == 1
    assert s["memory"]["gfm_kv_mb"] == {"mean": pytest.approx(2.0), "peak": 3.0}
    assert s["latency_ms"]["vlm"] == pytest.approx(20.0) and s["agent_calls"] == 6 and s["env_steps"] == 6
    assert format_metric(s, "success") == "50.0" and format_metric(s, "distance_to_goal") == "1.00 (1 non-finite)"
    assert s["outcomes"]["success"] == 1 and s["outcomes"]["passed_never_stopped"] == 1
    summary = {**s, "config": EvalConfig().to_dict(), "episodes": 2, "planned": 3, "complete": False,
               "missing": ["3"], "config_hash": "abc"}
    text = run_report(summary)
    assert "INCOMPLETE: 1 missing" in text and "1.00 (1 non-finite)" in text and "GFM-KV" in text


def test_summary_and_report_give_episodes_per_minute_and_steps_per_second():
    records = [_record("1", 1.0, 1.0, [1] * 3), _record("2", 0.0, 2.0, [1] * 3)]
    records[1]["wall_s"], records[1]["steps"] = 3.0, 9  # 2 episodes, 12 steps in 4 s of episode time
    s = summarize(records)
    assert s["throughput"] == {"episodes_per_min": pytest.approx(30.0), "steps_per_s": pytest.approx(3.0)}
    summary = {**s, "config": EvalConfig().to_dict(), "episodes": 2, "planned": 2, "complete": True, "missing": [],
               "config_hash": "abc", "device": {"type": "cpu", "cpu_capability": "AVX512"}}
    assert "30.00 episodes/min, 3.00 steps/s (CPU capability AVX512)" in run_report(summary)
    assert summarize([{**records[0], "wall_s": 0.0}])["throughput"] is None  # no time measured: no rate
