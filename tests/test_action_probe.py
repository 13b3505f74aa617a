"""The action probes: the linear one reads actions that are linear in the features and stays at
chance on noise; the token-mean one needs its position embedding to tell where a token is; both
build their inputs from a feature cache frame by frame."""

from __future__ import annotations

import pytest
import torch
from world_support import world_root

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import Trajectories
from adageovln.errors import ConfigError, DatasetError
from adageovln.geometry import VGGT, VGGTConfig
from adageovln.training.action_probe import (
    ProbeConfig,
    action_probe,
    fit_probe,
    frame_targets,
    image_token_features,
    per_action_recall,
    probe_features,
    token_features,
)
from adageovln.training.feature_cache import FeatureCache, FeatureCacheConfig, build_feature_cache

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _separable(n, generator):
    y = torch.randint(0, 4, (n,), generator=generator)
    centres = torch.eye(4, 12) * 5
    return centres[y] + torch.randn(n, 12, generator=generator), y


def test_the_probe_reads_linearly_separable_actions_and_not_noise():
    g = torch.Generator().manual_seed(0)
    (xt, yt), (xv, yv) = _separable(800, g), _separable(200, g)
    config = ProbeConfig(epochs=20, batch=64, lr=1e-2)
    result = fit_probe(xt, yt, xv, yv, config)
    assert result["val"]["balanced_accuracy"] > 0.9
    assert result["majority_baseline_val"]["balanced_accuracy"] == pytest.approx(0.25)
    noise = fit_probe(torch.randn(800, 12, generator=g), yt, torch.randn(200, 12, generator=g), yv, config)
    assert noise["val"]["balanced_accuracy"] < 0.4


def _spike_at(n, generator, tokens=4, width=6):
    """The action is the token position that carries a spike: the same bag of tokens per class."""
    y = torch.randint(0, 4, (n,), generator=generator)
    x = torch.randn(n, tokens, width, generator=generator) * 0.3
    x[torch.arange(n), y, 0] += 3.0
    return x, y


def test_the_token_mean_probe_needs_its_position_embedding():
    g = torch.Generator().manual_seed(0)
    (xt, yt), (xv, yv) = _spike_at(1200, g), _spike_at(300, g)
    config = ProbeConfig(readout="token_mean", epochs=40, batch=64, lr=3e-3, hidden=16)
    assert fit_probe(xt, yt, xv, yv, config)["val"]["balanced_accuracy"] > 0.9
    blind = ProbeConfig(readout="token_mean", epochs=40, batch=64, lr=3e-3, hidden=16, position=False)
    assert fit_probe(xt, yt, xv, yv, blind)["val"]["balanced_accuracy"] < 0.4
    with pytest.raises(ValueError, match="3 dimensions"):
        fit_probe(xt[:, 0], yt, xv[:, 0], yv, config)
    with pytest.raises(ValueError, match="readout"):
        ProbeConfig(readout="mlp")


def test_per_action_recall_covers_the_actions_present():
    target = torch.tensor([1, 1, 1, 2, 0])
    out = per_action_recall(torch.tensor([1, 1, 2, 2, 1]), target)
    assert out == {"STOP": 0.0, "MOVE_FORWARD": pytest.approx(2 / 3), "TURN_LEFT": 1.0,
                   "balanced_accuracy": pytest.approx((0 + 2 / 3 + 1) / 3)}


def test_probe_features_are_pooled_frames_and_their_change(tmp_path):
    write_synthetic(tmp_path / "traj", num_trajectories=2, frames=5, size=64)
    trajectories = Trajectories(tmp_path / "traj")
    torch.manual_seed(0)
    gfm = VGGT(VGGTConfig.preset("tiny")).eval()
    config = FeatureCacheConfig(depths=(23,), image_size=(56, 84), dtype="float32")
    build_feature_cache(gfm, trajectories, tmp_path / "cache", config, progress=False)
    x, y = probe_features(tmp_path / "traj", tmp_path / "cache", 23, (2, 3))
    frames = sum(e.num_frames for e in trajectories.entries)
    width = 2 * gfm.config.feature_dim * 6
    assert x.shape == (frames, width) and y.tolist() == [a for e in trajectories.entries for a in e.step_labels()]
    first = FeatureCache(tmp_path / "cache").features(trajectories.entries[0].id)[23]  # [5, 4*6, 2C]
    grid = first.reshape(5, 4, 6, -1)
    half = width // 2
    top_left = grid[1, :2, :2].mean(dim=(0, 1))  # pooled cell (0, 0) of frame 1, every channel
    assert torch.allclose(x[1, :half:6], top_left, atol=1e-5)  # channel-major, 6 cells per channel
    assert torch.allclose(x[0, half:], torch.zeros(half))  # frame 0 has no change
    assert torch.allclose(x[1, half:], x[1, :half] - x[0, :half], atol=1e-6)
    result = action_probe(tmp_path / "traj", tmp_path / "cache", tmp_path / "traj", tmp_path / "cache",
                          ProbeConfig(epochs=2, depth=23, pool=(2, 3)))
    assert 0 <= result["val"]["balanced_accuracy"] <= 1 and result["samples"]["val"] == frames
    tokens, y_tokens = token_features(tmp_path / "traj", tmp_path / "cache", 23)
    assert tokens.shape == (frames, 2 * 3, 4 * gfm.config.feature_dim) and torch.equal(y_tokens, y)
    block = first.reshape(5, 4, 6, -1)[1, 2:4, 0:2].reshape(4, -1)  # group (1, 0) of frame 1: rows 2-3, cols 0-1
    assert torch.allclose(tokens[1, 3], block.reshape(-1))
    result = action_probe(tmp_path / "traj", tmp_path / "cache", tmp_path / "traj", tmp_path / "cache",
                          ProbeConfig(epochs=2, depth=23, readout="token_mean"))
    assert 0 <= result["val"]["balanced_accuracy"] <= 1 and result["config"]["readout"] == "token_mean"
    x_one, _ = probe_features(tmp_path / "traj", tmp_path / "cache", 23, (2, 3), limit=1)
    assert torch.equal(x_one, x[: trajectories.entries[0].num_frames])
    with pytest.raises(ValueError, match="--depth"):
        probe_features(tmp_path / "traj", tmp_path / "cache", 11, (2, 3))


def test_the_probe_reads_seven_room_classes_when_the_target_is_rooms():
    g = torch.Generator().manual_seed(0)

    def rooms(n):
        y = torch.randint(0, 7, (n,), generator=g)
        return torch.eye(7, 12)[y] * 5 + torch.randn(n, 12, generator=g), y

    (xt, yt), (xv, yv) = rooms(1400), rooms(350)
    result = fit_probe(xt, yt, xv, yv, ProbeConfig(target="rooms", epochs=20, batch=64, lr=1e-2))
    assert set(result["val"]) == {"bedroom", "kitchen", "living room", "bathroom", "hallway", "office", "dining room",
                                  "balanced_accuracy"}
    assert result["val"]["balanced_accuracy"] > 0.9
    assert result["majority_baseline_val"]["balanced_accuracy"] == pytest.approx(1 / 7)
    with pytest.raises(ValueError, match="target"):
        ProbeConfig(target="windows")


def test_the_rooms_target_is_the_room_type_at_each_pose(tmp_path):
    from adageovln.envs.world.house import ROOM_TYPES

    house = world_root(tmp_path)
    rooms = frame_targets("rooms", tmp_path / "world")
    entry = Trajectories(tmp_path / "traj").entries[0]
    expected = [ROOM_TYPES.index(r.type) for r in house.rooms] * 5
    assert rooms(entry) == expected[:5]
    assert frame_targets("actions")(entry) == entry.step_labels()[:5]
    with pytest.raises(DatasetError, match="scenes/ folder"):
        frame_targets("rooms", tmp_path / "traj")
    plain = tmp_path / "plain"
    write_synthetic(plain, num_trajectories=1, frames=3, size=64)
    with pytest.raises(DatasetError, match="no scene_id"):
        rooms(Trajectories(plain).entries[0])
    # the held-out set's targets come from its own build where one is given
    from adageovln.policy import AdaGeoVLNPolicy

    policy = AdaGeoVLNPolicy.from_preset("tiny").eval()
    config = ProbeConfig(epochs=1, target="rooms")
    traj = tmp_path / "traj"
    same = action_probe(traj, None, traj, None, config, world=tmp_path / "world", policy=policy,
                        val_world=tmp_path / "world")
    assert same["samples"]["val"] == sum(e.num_frames for e in Trajectories(traj).entries)
    with pytest.raises(DatasetError, match="scenes/ folder"):
        action_probe(traj, None, traj, None, config, world=tmp_path / "world", policy=policy, val_world=traj)


def _posed_world(tmp_path):
    """A world root whose first trajectory stands at its first room's centre facing the four ways,
    then once outside the house: (house, poses [5, 4])."""
    import json
    import math

    house = world_root(tmp_path)
    path = tmp_path / "traj" / "annotations.json"
    entries = json.loads(path.read_text())
    room = house.rooms[0]
    poses = [[room.center[0], 0.0, room.center[1], k * math.pi / 2] for k in range(4)] + [[-50.0, 0.0, -50.0, 0.0]]
    entries[0]["poses"] = poses
    path.write_text(json.dumps(entries))
    return house, poses


def test_the_objects_target_is_the_nearest_landmark_in_view_at_each_pose(tmp_path):
    from adageovln.envs.world.goal_view import nearest_in_view
    from adageovln.training.action_probe import COLOR_CLASSES, OBJECT_CLASSES

    house, poses = _posed_world(tmp_path)
    objects = frame_targets("objects", tmp_path / "world", view_m=6.0)(Trajectories(tmp_path / "traj").entries[0])
    expected = []
    for x, y, z, heading in poses:
        seen = nearest_in_view(house, (x, y, z), heading, 6.0, 90.0)
        expected.append(0 if seen is None else OBJECT_CLASSES.index(seen.category))
    assert objects == expected
    assert objects[-1] == 0  # outside the house: nothing
    assert any(c > 0 for c in objects[:4])  # a room's centre sees some landmark at one of four headings
    assert frame_targets("objects", tmp_path / "world", view_m=1e-3)(Trajectories(tmp_path / "traj").entries[0]) == [0] * 5
    colors = frame_targets("colors", tmp_path / "world", view_m=6.0)(Trajectories(tmp_path / "traj").entries[0])
    named = [nearest_in_view(house, (x, y, z), heading, 6.0, 90.0) for x, y, z, heading in poses]
    assert colors == [0 if o is None else COLOR_CLASSES.index(o.color or "unnamed") for o in named]
    assert [c > 0 for c in colors] == [o > 0 for o in objects]  # a colour exactly where an object is seen


def test_the_doors_target_is_the_room_the_nearest_doorway_in_view_opens_into(tmp_path):
    from adageovln.envs.world.goal_view import DOORWAY_VIEW_M, doorway_in_view
    from adageovln.training.action_probe import DOOR_CLASSES

    house, poses = _posed_world(tmp_path)
    assert house.doorways
    doors = frame_targets("doors", tmp_path / "world")(Trajectories(tmp_path / "traj").entries[0])
    expected = []
    for x, y, z, heading in poses:
        seen = doorway_in_view(house, (x, y, z), heading, DOORWAY_VIEW_M, 90.0)
        expected.append(0 if seen is None else DOOR_CLASSES.index(house.rooms[seen[1]].type))
    assert doors == expected
    assert doors[-1] == 0 and any(d > 0 for d in doors[:4])  # outside: none; the room's centre sees a doorway
    assert all(DOOR_CLASSES[d] != house.rooms[0].type for d in doors if d > 0 and len({r.type for r in house.rooms}) ==
               len(house.rooms))  # a doorway leads out of the room (when room types are distinct)


def test_image_token_features_are_the_policys_own_tokens(tmp_path):
    import numpy as np

    from adageovln.policy import AdaGeoVLNPolicy

    write_synthetic(tmp_path / "traj", num_trajectories=2, frames=4, size=64)
    trajectories = Trajectories(tmp_path / "traj")
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny").eval()
    tokens, y = image_token_features(tmp_path / "traj", policy, pooled=False)
    per_image = policy.processor.config.tokens_per_image
    assert tokens.shape == (8, per_image, policy.vlm.config.text_config.hidden_size)
    assert y.tolist() == [a for e in trajectories.entries for a in e.step_labels()]
    rgb = trajectories.rgb(1, [2])[0]
    with torch.no_grad():
        own = policy.encode_images(policy.processor.preprocess(np.ascontiguousarray(rgb))[1], 1)
    assert torch.allclose(tokens[4 + 2], own.float(), atol=1e-5)  # trajectory 1, frame 2
    pooled, _ = image_token_features(tmp_path / "traj", policy, pooled=True)
    width = tokens.shape[-1]
    assert torch.allclose(pooled[:, :width], tokens.mean(1), atol=1e-6)
    assert torch.allclose(pooled[4, width:], torch.zeros(width))  # a trajectory's first frame has no change
    assert torch.allclose(pooled[6, width:], tokens[6].mean(0) - tokens[5].mean(0), atol=1e-6)
    result = action_probe(tmp_path / "traj", None, tmp_path / "traj", None, ProbeConfig(epochs=2), policy=policy)
    assert result["samples"]["val"] == 8 and result["features"] == 2 * width
    with pytest.raises(ConfigError, match="feature cache of both trajectory sets.*--val-cache"):
        action_probe(tmp_path / "traj", None, tmp_path / "traj", None, ProbeConfig(epochs=2))


def test_marked_only_probes_the_weighted_frames_alone_and_encodes_only_them(tmp_path):
    from adageovln.data.annotations import write_linked_root
    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.training.action_probe import marked_frames_only
    from adageovln.training.frame_weights import scale_frames

    write_synthetic(tmp_path / "traj", num_trajectories=2, frames=4, size=64)
    entries = Trajectories(tmp_path / "traj").entries
    marked = {0: [1, 3], 1: [2]}  # trajectory index -> weighted frames
    write_linked_root(tmp_path / "traj", tmp_path / "marked",
                      [scale_frames(e, marked[i], 2.0) for i, e in enumerate(entries)])
    targets = marked_frames_only(frame_targets("actions"))
    marked_entries = Trajectories(tmp_path / "marked").entries
    labels = [e.step_labels() for e in entries]
    assert targets(marked_entries[0]) == [-1, labels[0][1], -1, labels[0][3]]
    assert targets(entries[0]) == [-1] * 4  # no frame_weights: nothing marked
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny").eval()
    every, _ = image_token_features(tmp_path / "traj", policy, pooled=False)
    tokens, y = image_token_features(tmp_path / "marked", policy, pooled=False, targets=targets)
    assert y.tolist() == [labels[0][1], labels[0][3], labels[1][2]]
    assert torch.allclose(tokens, every[[1, 3, 4 + 2]], atol=1e-5)  # the same tokens as encoding every frame
    config = ProbeConfig(epochs=2, readout="token_mean", marked_only=True)
    result = action_probe(tmp_path / "marked", None, tmp_path / "marked", None, config, policy=policy)
    assert result["samples"] == {"train": 3, "val": 3}
    with pytest.raises(DatasetError, match="no frame has a class.*mark-looks"):
        action_probe(tmp_path / "traj", None, tmp_path / "marked", None, config, policy=policy)


def test_probe_actions_cli_needs_the_caches_or_a_policy(tmp_path, capsys):
    from adageovln.cli import main
    from adageovln.training.action_probe import TARGET_CLASSES, TARGET_DESCRIPTIONS

    assert set(TARGET_DESCRIPTIONS) == set(TARGET_CLASSES)  # every target the CLI offers is described

    write_synthetic(tmp_path / "traj", num_trajectories=1, frames=3, size=64)
    root = str(tmp_path / "traj")
    assert main(["probe-actions", "--data", root, "--val-data", root, "--cache", root]) == 2
    assert "--cache and --val-cache" in capsys.readouterr().err
    assert main(["probe-actions", "--data", root, "--val-data", root, "--cache", root, "--val-cache", root,
                 "--target", "rooms"]) == 2  # no --world: the houses are unknown
    assert "has no scenes/ folder" in capsys.readouterr().err
