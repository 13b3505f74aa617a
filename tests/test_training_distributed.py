"""Multi-process training: 2 gloo processes (torchrun), data parallel (DDP) and sharded (FSDP2,
ended and resumed midway), give the losses and parameters of 1 process on the same global batch."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.training.loop import LoopConfig
from adageovln.training.sft import sft_preset, train_policy

REPO = Path(__file__).resolve().parents[1]


def _losses(run: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


@pytest.mark.skipif(shutil.which("torchrun") is None, reason="torchrun is not on PATH")
def test_two_processes_ddp_and_fsdp_match_one_process(tmp_path):
    write_synthetic(tmp_path / "data", num_trajectories=3, frames=4, size=64)
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    # the FSDP run ends at step 2 and resumes from that checkpoint: weights and optimizer state come back
    for name, sharding, extra in (("two", "none", []), ("fsdp", "fsdp", ["--end-at", "2"]), ("fsdp", "fsdp", ["--resume"])):
        cmd = [shutil.which("torchrun"), "--standalone", "--nproc_per_node", "2", "-m", "adageovln.cli", "train",
               "--preset", "tiny", "--data", str(tmp_path / "data"), "--out", str(tmp_path / name), "--max-steps", "3",
               "--batch", "4", "--save-every", "2", "--threads", "1", "--sharding", sharding, *extra]
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300, check=False)
        assert done.returncode == 0, (name, extra, done.stderr[-3000:])
        assert ("resumed from" in done.stdout) == ("--resume" in extra)

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = sft_preset("tiny")
        config.data = str(tmp_path / "data")
        config.loop = LoopConfig(max_steps=3, global_batch=4, grad_accum=2, save_every=0, log_every=1)
        task, _ = train_policy(config, tmp_path / "one", log=lambda m: None)  # 1 process, 2 micro-batches
    finally:
        torch.set_num_threads(previous)
    one = _losses(tmp_path / "one")
    b = task.policy.state_dict()
    for name in ("two", "fsdp"):
        other = _losses(tmp_path / name)
        assert sorted(other) == sorted(one) == [1, 2, 3], name
        for step in one:
            assert other[step] == pytest.approx(one[step], rel=1e-5, abs=1e-6), (name, step)
        a = load_file(str(tmp_path / name / "final" / "model.safetensors"))
        assert set(a) <= set(b) and len(a) > 0
        for key in a:
            assert torch.allclose(a[key], b[key], rtol=1e-4, atol=1e-6), (name, key)
    # the FSDP checkpoint (gathered on rank 0) is a loadable policy folder
    from adageovln.policy import AdaGeoVLNPolicy

    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "fsdp" / "final")
    assert all(torch.allclose(loaded.state_dict()[k], b[k], rtol=1e-4, atol=1e-6) for k in b)
