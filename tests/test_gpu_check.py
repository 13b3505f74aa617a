"""The prepared GPU check (`benchmarks/gpu_check.py`) runs on the CPU with tiny dimensions."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from eval_support import REPO_ROOT, cli_env

FRAMES = 8
TOKENS = 21  # tiny GFM at the tiny preset's 56×56 input: 1 camera + 4 registers + 4×4 patches
LAYERS, HEAD_WIDTH, FP32 = 24, 32, 4  # tiny VGGT: 24 global layers, embed 32 (= heads × head_dim)
BUDGET = LAYERS * TOKENS * 4  # navigation: 4 frames' worth of layer-tokens


def test_gpu_check_runs_on_cpu_with_tiny_dims(tmp_path):
    out = tmp_path / "gpu_check.json"
    done = subprocess.run(
        [sys.executable, str(REPO_ROOT / "benchmarks" / "gpu_check.py"), "--preset", "tiny", "--device", "cpu",
         "--dtype", "fp32", "--frames", str(FRAMES), "--budget", str(BUDGET), "--threads", "1", "--out", str(out)],
        env=cli_env(), capture_output=True, text=True, timeout=300, check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["complete"] and report["dtype"] == "fp32" and report["tokens_per_frame"] == TOKENS
    assert report["machine"]["cpu_capability"] and "matmul_gflops" in report["machine"]
    rows = {r["strategy"]: r for r in report["strategies"]}
    assert list(rows) == ["navigation", "start_recent_8+48", "full"]
    frame_bytes = 2 * LAYERS * TOKENS * HEAD_WIDTH * FP32
    # full keeps every frame; 8 frames are inside start+recent 8+48, so it keeps them all too
    assert rows["full"]["gfm_kv_mb"]["final"] * 1e6 == pytest.approx(FRAMES * frame_bytes)
    assert rows["start_recent_8+48"]["gfm_kv_mb"]["final"] == rows["full"]["gfm_kv_mb"]["final"]
    # navigation holds at most its budget after each selection
    assert rows["navigation"]["gfm_kv_mb"]["peak"] * 1e6 <= BUDGET * 2 * HEAD_WIDTH * FP32
    for r in rows.values():
        assert r["frames"] == FRAMES and r["steps_per_s"] > 0
        assert r["gfm_ms"]["mean"] > 0 and r["vlm_ms"]["mean"] > 0 and r["retention_ms"]["mean"] >= 0
        assert r["max_memory_allocated_bytes"] is None  # CUDA only
    assert "navigation" in done.stdout and "Alloc." in done.stdout
