"""Vision pretraining (`training.pretrain_vision`): frames labelled from their house and pose, only
the vision tower trains, the result is a policy checkpoint, the loss falls on data it can fit."""

from __future__ import annotations

import json

import pytest
import torch
from world_support import world_root

from adageovln.data.trajectories import Trajectories
from adageovln.errors import ConfigError
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.training.action_probe import frame_targets
from adageovln.training.loop import LoopConfig, OptimConfig
from adageovln.training.pretrain_vision import HEADS_FILE, VisionPretrainConfig, WorldFrames, pretrain_vision

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def setup(tmp_path):
    world_root(tmp_path, trajectories=2, frames=5)
    torch.manual_seed(0)
    AdaGeoVLNPolicy.from_preset("tiny").save_pretrained(tmp_path / "init")
    return tmp_path


def _config(root, steps: int, **kwargs) -> VisionPretrainConfig:
    return VisionPretrainConfig(init=str(root / "init"), data=[str(root / "traj")], val_data=str(root / "traj"),
                                world=str(root / "world"), hidden=16, val_frames=10,
                                optim=OptimConfig(lr=kwargs.pop("lr", 3e-3), warmup_steps=1),
                                loop=LoopConfig(max_steps=steps, global_batch=5, save_every=steps, log_every=1,
                                                val_every=0), **kwargs)


def test_every_frame_carries_its_targets_from_the_house_and_its_pose(setup):
    frames = WorldFrames([str(setup / "traj")], str(setup / "world"), ("objects", "rooms", "doors"), 3.0, 90.0)
    entries = Trajectories(setup / "traj").entries
    assert len(frames) == sum(e.num_frames for e in entries) == 10
    expected = [[o, r, d] for e in entries for o, r, d in zip(frame_targets("objects", setup / "world")(e),
                                                             frame_targets("rooms", setup / "world")(e),
                                                             frame_targets("doors", setup / "world")(e), strict=True)]
    assert frames.targets.tolist() == expected
    assert frames.index[7] == (0, 1, 2)
    assert VisionPretrainConfig().targets == ("objects", "colors", "rooms")  # doors only when asked for


def test_only_the_vision_tower_trains_and_the_result_is_a_policy_checkpoint(setup):
    before = AdaGeoVLNPolicy.from_pretrained(setup / "init")
    _, result = pretrain_vision(_config(setup, 3), setup / "run", log=lambda _m: None)
    assert result.steps == 3 and (setup / "run" / "final" / HEADS_FILE).is_file()
    after = AdaGeoVLNPolicy.from_pretrained(setup / "run" / "final")
    old, new = before.state_dict(), after.state_dict()
    changed = {k for k in old if not torch.equal(old[k], new[k])}
    assert changed and all(k.startswith("vlm.model.visual.") for k in changed)
    summary = json.loads((setup / "run" / "final" / "training_summary.json").read_text())
    assert 0.0 <= summary["validation"]["val_rooms_balanced"] <= 1.0 and summary["validation"]["val_frames"] == 10
    again, done = pretrain_vision(_config(setup, 3), setup / "run", resume=True, log=lambda _m: None)
    assert again is None and done.steps == 3  # finished before: nothing loaded


def test_the_loss_falls_on_frames_it_can_fit(setup):
    pretrain_vision(_config(setup, 40, targets=("rooms",), lr=1e-2), setup / "fit", log=lambda _m: None)
    losses = [json.loads(line)["loss"] for line in (setup / "fit" / "log.jsonl").read_text().splitlines()
              if '"loss"' in line]
    assert len(losses) == 40 and sum(losses[-5:]) / 5 < 0.5 * sum(losses[:5]) / 5


def test_bad_input_is_one_clear_error(setup):
    with pytest.raises(ConfigError, match="subset of"):
        VisionPretrainConfig(targets=("windows",))
    with pytest.raises(ConfigError, match="--init"):
        pretrain_vision(VisionPretrainConfig(data=[str(setup / "traj")], world=str(setup / "world")), setup / "x")


def test_the_held_out_frames_may_come_from_another_world(setup, tmp_path):
    import shutil

    from adageovln.errors import DatasetError
    from adageovln.training.pretrain_vision import VisionTask

    shutil.copytree(setup / "world", tmp_path / "other")
    task = VisionTask(_config(setup, 1, val_world=str(tmp_path / "other")))
    assert len(task.val) == 10
    with pytest.raises(DatasetError, match="scenes/ folder"):
        VisionTask(_config(setup, 1, val_world=str(tmp_path / "nowhere")))
