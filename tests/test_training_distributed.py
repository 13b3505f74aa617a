"""Data-parallel training: 2 gloo processes (torchrun) give the losses and parameters of 1 process
on the same global batch."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from adageovln.training.loop import LoopConfig
from adageovln.training.sft import sft_preset, train_policy
from training_support import write_synthetic

REPO = Path(__file__).resolve().parents[1]


def _losses(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


@pytest.mark.skipif(shutil.which("torchrun") is None, reason="torchrun is not on PATH")
def test_two_process_ddp_matches_one_process(tmp_path):
    write_synthetic(tmp_path / "data", num_trajectories=3, frames=4, size=64)
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    cmd = [shutil.which("torchrun"), "--standalone", "--nproc_per_node", "2", "-m", "adageovln.cli", "train",
           "--preset", "tiny", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "two"), "--max-steps", "3",
           "--batch", "4", "--save-every", "0", "--threads", "1"]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = sft_preset("tiny")
        config.data = str(tmp_path / "data")
        config.loop = LoopConfig(max_steps=3, global_batch=4, grad_accum=2, save_every=0, log_every=1)
        task, _ = train_policy(config, tmp_path / "one", log=lambda m: None)  # 1 process, 2 micro-batches
    finally:
        torch.set_num_threads(previous)
    two, one = _losses(tmp_path / "two"), _losses(tmp_path / "one")
    assert sorted(two) == sorted(one) == [1, 2, 3]
    for step in one:
        assert two[step] == pytest.approx(one[step], rel=1e-5, abs=1e-6), step
    a = load_file(str(tmp_path / "two" / "final" / "model.safetensors"))
    b = {k: v for k, v in task.policy.state_dict().items()}
    assert set(a) <= set(b)
    for key in a:
        assert torch.allclose(a[key], b[key], rtol=1e-4, atol=1e-6), key
