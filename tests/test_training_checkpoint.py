"""Checkpoints: exact resume after a kill, corrupt and incompatible checkpoints are clear errors."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.training.checkpoint import CheckpointError, CheckpointManager
from adageovln.training.loop import LoopConfig
from adageovln.training.sft import SFTTask, sft_preset, train_policy

REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt_data")
    write_synthetic(root, num_trajectories=3, frames=4, size=64)
    return root


def _config(data):
    config = sft_preset("tiny")
    config.data = str(data)
    config.fusion = {"scale_init": 0.5}
    config.loop = LoopConfig(max_steps=4, global_batch=4, grad_accum=2, save_every=2, log_every=1)
    return config


def _quiet(_message):
    pass


def test_resume_after_an_interruption_gives_the_uninterrupted_parameters(data, tmp_path):
    config = _config(data)
    straight, _ = train_policy(config, tmp_path / "straight", log=_quiet)
    # killed after step 3: the step-2 checkpoint survives, step 3 is lost and redone on resume
    train_policy(config, tmp_path / "killed", stop_after=3, log=_quiet)
    resumed, result = train_policy(config, tmp_path / "killed", resume=True, log=_quiet)
    assert result.resumed_from == 2 and result.steps == 4
    a, b = straight.policy.state_dict(), resumed.policy.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    log_straight = (tmp_path / "straight" / "log.jsonl").read_text().splitlines()
    log_resumed = (tmp_path / "killed" / "log.jsonl").read_text().splitlines()
    losses = lambda lines: {json.loads(x)["step"]: json.loads(x)["loss"] for x in lines if "loss" in x}
    assert losses(log_straight) == losses(log_resumed)  # the redone step 3 equals the lost one


def test_end_at_saves_that_step_on_the_full_schedule_and_resume_goes_on(data, tmp_path):
    config = _config(data)
    straight, _ = train_policy(config, tmp_path / "straight", log=_quiet)
    _, ended = train_policy(config, tmp_path / "ended", end_at=3, log=_quiet)  # 3 is not a save_every multiple
    assert ended.steps == 3 and (tmp_path / "ended" / "checkpoints" / "latest").read_text().strip() == "step_00000003"
    assert not (tmp_path / "ended" / "final").exists()
    lrs = lambda run: [json.loads(x)["lr"] for x in (tmp_path / run / "log.jsonl").read_text().splitlines()]
    assert lrs("ended") == lrs("straight")[:3]  # the 4-step cosine, not a 3-step one
    resumed, result = train_policy(config, tmp_path / "ended", resume=True, log=_quiet)
    assert result.resumed_from == 3 and result.steps == 4
    a, b = straight.policy.state_dict(), resumed.policy.state_dict()
    assert all(torch.equal(a[key], b[key]) for key in a)
    with pytest.raises(ValueError, match=r"end_at must be in 1\.\.max_steps \(4\), got 5"):
        train_policy(config, tmp_path / "late", end_at=5, log=_quiet)


def test_resuming_a_finished_run_leaves_its_final_folder_as_it_was(data, tmp_path):
    from adageovln.checkpoints import checkpoint_digest

    config = _config(data)
    train_policy(config, tmp_path / "run", log=_quiet)
    final = tmp_path / "run" / "final"
    summary, digest = (final / "training_summary.json").read_text(), checkpoint_digest(final)
    messages = []
    task, result = train_policy(config, tmp_path / "run", resume=True, log=messages.append)
    assert task is None  # nothing loaded: no model, data or cache
    assert result.resumed_from == 4 and result.steps == 4 and not result.writes_final
    assert result.last_metrics == json.loads(summary)["last"] != {}  # the first session's last metrics
    assert (final / "training_summary.json").read_text() == summary  # not the resumed session's empty one
    assert checkpoint_digest(final) == digest  # evaluations keyed on the digest still resume
    assert sum("had finished before" in m for m in messages) == 1
    config.optim.lr *= 2  # another config is not "finished": the resume's config check refuses it
    with pytest.raises(CheckpointError, match="different config"):
        train_policy(config, tmp_path / "run", resume=True, log=_quiet)


def test_a_run_killed_after_its_last_checkpoint_writes_final_on_resume(data, tmp_path):
    config = _config(data)
    train_policy(config, tmp_path / "run", log=_quiet)
    final = tmp_path / "run" / "final"
    shutil.rmtree(final)  # as if killed between the step-4 checkpoint and writing final/
    task, result = train_policy(config, tmp_path / "run", resume=True, log=_quiet)
    assert task is not None and result.writes_final
    assert (final / "training_summary.json").is_file() and (final / "model.safetensors").is_file()


def test_geometry_pretraining_killed_by_sigkill_resumes_exactly(tmp_path):
    write_synthetic(tmp_path / "data", num_trajectories=2, frames=4, size=28)
    env = {**os.environ, "PYTHONPATH": str(REPO / "src"), "OMP_NUM_THREADS": "1"}
    base = [sys.executable, "-m", "adageovln.cli", "pretrain-geometry", "--preset", "tiny", "--data", str(tmp_path / "data"),
            "--max-steps", "8", "--save-every", "2", "--threads", "1"]
    from adageovln.training.pretrain_geometry import geometry_preset, pretrain_geometry

    config = geometry_preset("tiny")  # the same run as the command line's, uninterrupted and in process
    config.data = str(tmp_path / "data")
    config.loop.max_steps, config.loop.save_every = 8, 2
    pretrain_geometry(config, tmp_path / "straight", log=_quiet)
    proc = subprocess.Popen([*base, "--out", str(tmp_path / "killed")], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    latest = tmp_path / "killed" / "checkpoints" / "latest"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if latest.is_file() and latest.read_text().strip() >= "step_00000004":
            break
        time.sleep(0.05)
    killed = proc.poll() is None
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert killed, "the run finished before it could be killed; raise --max-steps"
    assert not (tmp_path / "killed" / "final").exists()
    out = subprocess.run([*base, "--out", str(tmp_path / "killed"), "--resume"], env=env, check=True,
                         capture_output=True, text=True)
    assert "resumed from" in out.stdout
    a = load_file(str(tmp_path / "straight" / "final" / "model.safetensors"))
    b = load_file(str(tmp_path / "killed" / "final" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_corrupt_and_incomplete_checkpoints_are_clear_errors(data, tmp_path):
    config = _config(data)
    train_policy(config, tmp_path / "run", log=_quiet)
    task = SFTTask(config)
    from adageovln.training.loop import config_dict

    manager = CheckpointManager(tmp_path / "run", {"command": "train", **config_dict(config)})
    folder = manager.latest()
    weights = folder / "model" / "model.safetensors"
    blob = bytearray(weights.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    weights.write_bytes(bytes(blob))
    with pytest.raises(CheckpointError, match="does not match its sha256"):
        manager.load(task.load_pretrained)
    (folder / "manifest.json").unlink()
    with pytest.raises(CheckpointError, match="incomplete"):
        manager.load(task.load_pretrained)
    with pytest.raises(CheckpointError, match="incomplete"):
        train_policy(config, tmp_path / "run", resume=True, log=_quiet)


def test_incompatible_resume_and_reused_folders_are_refused(data, tmp_path):
    config = _config(data)
    train_policy(config, tmp_path / "run", stop_after=2, log=_quiet)
    with pytest.raises(CheckpointError, match="already holds a run; pass --resume"):
        train_policy(config, tmp_path / "run", log=_quiet)
    cadence = _config(data)
    cadence.loop.log_every, cadence.loop.val_every = 5, 3  # logging / validation cadence may change on resume
    train_policy(cadence, tmp_path / "run", resume=True, stop_after=3, log=_quiet)
    changed = _config(data)
    changed.optim.lr = 5e-3
    with pytest.raises(CheckpointError, match=r"different config .*lr: 0.001 -> 0.005"):
        train_policy(changed, tmp_path / "run", resume=True, log=_quiet)


def test_saved_checkpoint_is_a_loadable_policy_folder(data, tmp_path):
    config = _config(data)
    task, _ = train_policy(config, tmp_path / "run", log=_quiet)
    from adageovln.policy import AdaGeoVLNPolicy

    folder = CheckpointManager(tmp_path / "run", {}).latest() / "model"
    loaded = AdaGeoVLNPolicy.from_pretrained(folder)
    a, b = task.policy.state_dict(), loaded.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "run" / "final" / "training_summary.json").is_file()


def test_exported_float16_checkpoint_loads_with_rounded_weights(data, tmp_path):
    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.training.export import export_checkpoint

    config = _config(data)
    task = SFTTask(config)
    task.policy.save_pretrained(tmp_path / "src")
    sizes = export_checkpoint(tmp_path / "src", tmp_path / "small")
    assert sizes["weights_bytes_after"] < 0.6 * sizes["weights_bytes_before"]
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "small")
    assert loaded.dtype == torch.float32
    for key, value in task.policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value.half().float()), key
    for key, value in task.policy.gfm.state_dict().items():
        assert torch.equal(loaded.gfm.state_dict()[key], value.half().float()), key
    with pytest.raises(FileExistsError, match="exists"):
        export_checkpoint(tmp_path / "src", tmp_path / "small")


def test_a_run_saved_with_the_boolean_bf16_flag_resumes_under_loop_dtype(tmp_path):
    from adageovln.training.checkpoint import fingerprint

    new = {"loop": {"max_steps": 4, "global_batch": 2, "dtype": "fp32", "save_every": 2}, "optim": {"lr": 1e-3}}
    old = {"loop": {"max_steps": 4, "global_batch": 2, "bf16": False, "save_every": 5}, "optim": {"lr": 1e-3}}
    assert fingerprint(new) == fingerprint(old)
    assert fingerprint({**new, "loop": {**new["loop"], "dtype": "bf16"}}) == fingerprint({**old, "loop": {**old["loop"], "bf16": True}})
    assert fingerprint({**new, "loop": {**new["loop"], "dtype": "auto"}}) != fingerprint(old)
    # a run folder and a checkpoint written before the rename are accepted by the new config
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "run_config.json").write_text(json.dumps(old))
    before = CheckpointManager(tmp_path / "run", old)
    before.save(2, lambda folder: folder.mkdir(), {})
    after = CheckpointManager(tmp_path / "run", new)
    after.start(resume=True)
    assert after.verify(after.latest())["step"] == 2


def test_a_run_saved_before_init_processor_existed_still_resumes():
    from adageovln.training.checkpoint import fingerprint

    old = {"command": "train", "init": "runs/a", "processor": {"num_history": 4}, "loop": {"max_steps": 4}}
    assert fingerprint({**old, "init_processor": {}}) == fingerprint(old)
    assert fingerprint({**old, "init_processor": {"answer_history": "hidden"}}) != fingerprint(old)
