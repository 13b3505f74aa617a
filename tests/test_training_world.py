"""Training data from the built-in world: oracle and gt-replay trajectories match the build's gt,
DAgger labels the learner's states with the teacher, and the agent-loop evaluation reports the
world's metrics (the oracle as an actor succeeds)."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from adageovln.constants import STOP, TURN_LEFT, TURN_RIGHT
from adageovln.data.episodes import find_episode_file, find_gt_file, load_gt
from adageovln.data.trajectories import Trajectories, TrajectoryWriter
from adageovln.envs.world.build import SplitSizes, WorldBuildConfig, build_world
from adageovln.envs.world.goal_view import GoalView
from adageovln.envs.world.house import ROOM_TYPES
from adageovln.evaluation.rollouts import forward_until_blocked
from adageovln.evaluation.world_eval import evaluate_in_world, world_env
from adageovln.training.collection import collect_dagger, collect_in_world, world_teacher


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("world")
    cfg = WorldBuildConfig(train_houses=1, val_unseen_houses=1, r2r_paths=SplitSizes(2, 1, 2),
                           rxr_paths=SplitSizes(1, 1, 1), r2r_instructions_per_path=2)
    build_world(out, cfg, progress=False)
    return out


def _gt(world, split):
    return load_gt(find_gt_file(find_episode_file(world, "r2r", split)))


def test_oracle_and_gt_replay_trajectories_follow_the_gt(world, tmp_path):
    gt = _gt(world, "train")
    stats = collect_in_world(world, "r2r", "train", tmp_path / "oracle", with_geometry=True)
    assert stats.written == 2 and stats.dropped == {}
    data = Trajectories(tmp_path / "oracle")
    in_view = 0
    for entry in data.entries:
        assert len(entry.instructions) == 2  # the path's two episodes share one trajectory
        first = gt[entry.extra["episode_ids"][0]]
        labels = entry.step_labels()
        assert labels[-1] == 0 and abs(len(labels) - len(first.actions)) <= 0.2 * len(first.actions)
        assert data.has_geometry(entry.id) and data.cameras(entry.id).extrinsics.shape == (entry.num_frames, 3, 4)
        assert data.rgb(entry.id, [0])[0].shape == (224, 224, 3)
        # per frame: the pose [x, y, z, heading] and the room the route enters next (the goal room at the end)
        poses, subgoals = np.array(entry.extra["poses"]), entry.extra["subgoal_rooms"]
        assert poses.shape == (entry.num_frames, 4) and len(subgoals) == entry.num_frames
        cameras = data.cameras(entry.id)
        centres = -np.einsum("tji,tj->ti", cameras.extrinsics[:, :, :3], cameras.extrinsics[:, :, 3])
        assert np.abs(centres[:, [0, 2]] - poses[:, [0, 2]]).max() < 1e-3  # the camera stands above the pose
        env, episodes = world_env(world, "r2r", "train", render_depth=False)
        house = env.store.house(entry.extra["scene_id"])
        env.close()
        goal = next(e.goal_position for e in episodes if str(e.episode_id) == str(entry.extra["episode_ids"][0]))
        goal_room = house.rooms[house.room_at(poses[-1, 0], poses[-1, 2])].type
        assert subgoals[-1] == ROOM_TYPES.index(goal_room) and all(0 <= s < len(ROOM_TYPES) for s in subgoals)
        # the turns still needed to face the route agree with the oracle's own turns
        turns, labels = entry.extra["route_turns"], entry.step_labels()
        assert len(turns) == entry.num_frames and all(-1 <= k < 24 for k in turns)
        sides = [(a == TURN_LEFT) == (0 < k <= 12) for k, a in zip(turns, labels, strict=True)
                 if a in (TURN_LEFT, TURN_RIGHT) and k > 0]  # class 0 (straight on) is no side
        assert len(sides) >= 3 and sum(sides) >= 0.8 * len(sides)
        # the goal distance falls at most one bin per 0.25 m step, to the first (< 0.5 m) where the oracle stops
        bins = entry.extra["goal_distance_bins"]
        assert len(bins) == entry.num_frames and bins[-1] == 0 and bins[0] >= 3
        steps = list(itertools.pairwise(bins))
        assert all(a - b <= 1 for a, b in steps) and sum(a > b for a, b in steps) >= 3
        # where the frame sees the goal landmark, it stands in the landmark's room, within 3 m of it
        seen = entry.extra["goal_in_view"]
        view = GoalView(house, goal)
        assert len(seen) == entry.num_frames and set(seen) <= {0, 1}
        for flag, pose in zip(seen, poses, strict=True):
            here = house.room_at(pose[0], pose[2])
            if view.landmark is None:
                assert flag == (here == view.room)
            elif flag:
                assert here == view.landmark.room
                assert np.hypot(view.landmark.center[0] - pose[0], view.landmark.center[1] - pose[2]) <= 3.0
        in_view += sum(seen)
    assert in_view > 0  # the oracle walks up to its goals: some frames see their landmark
    replay = collect_in_world(world, "r2r", "train", tmp_path / "gt", mode="gt")
    assert replay.written == 2
    for entry in Trajectories(tmp_path / "gt").entries:
        assert entry.step_labels() == gt[entry.extra["episode_ids"][0]].actions  # exactly the gt, STOP last
    again = collect_in_world(world, "r2r", "train", tmp_path / "gt", mode="gt")
    assert again.written == 0 and again.skipped_existing == 2  # resumable


def test_an_interrupted_collection_keeps_the_trajectories_it_finished(world, tmp_path, monkeypatch):
    from adageovln.training import collection

    written = []

    def write_once_then_interrupt(*args, **kwargs):
        if written:
            raise KeyboardInterrupt  # Ctrl-C, or `kill` through the CLI, during the second trajectory
        written.append(args[1])
        real_write(*args, **kwargs)

    real_write = collection._write
    monkeypatch.setattr(collection, "_write", write_once_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        collect_in_world(world, "r2r", "train", tmp_path / "cut")
    assert [e.id for e in Trajectories(tmp_path / "cut").entries] == written  # flushed though fewer than 10
    monkeypatch.undo()
    again = collect_in_world(world, "r2r", "train", tmp_path / "cut")
    assert (again.written, again.skipped_existing) == (1, 1)


def test_dagger_labels_learner_states_with_the_teacher(world, tmp_path):
    env, episodes = world_env(world, "r2r", "train", render_depth=False)
    teacher_labels = []

    def teacher(env_, episode):
        label = world_teacher(env_, episode)

        def record():
            teacher_labels.append(label())
            return teacher_labels[-1]

        return record

    def learner(env_, episode):
        return lambda obs, info: 1  # always MOVE_FORWARD: leaves the oracle's path

    writer = TrajectoryWriter(tmp_path / "dagger")
    stats = collect_dagger(env, episodes[:1], writer, learner, teacher=teacher, beta=0.0, max_actions=12)
    env.close()
    entry = Trajectories(tmp_path / "dagger").entries[0]
    assert stats.written == 1 and entry.extra["collector"] == "dagger"
    assert entry.extra["executed_actions"] == [1] * len(entry.extra["executed_actions"])
    assert entry.step_labels() == teacher_labels and entry.num_frames == len(teacher_labels)
    assert set(teacher_labels) != {1}  # the teacher corrects the learner somewhere


def test_world_evaluation_reports_the_metrics(world, tmp_path):
    def oracle(env, episode):
        label = world_teacher(env, episode)
        return lambda obs, info: label()

    best = evaluate_in_world(world, oracle, "val_unseen")
    assert best["episodes"] == 4 and best["SR"] == 100.0 and best["OS"] == 100.0
    assert best["SPL"] > 80 and best["NE"] < 3.0 and best["nDTW"] > 50
    out = tmp_path / "new" / "folder" / "blind.jsonl"  # its folder is made before the first episode
    blind = evaluate_in_world(world, forward_until_blocked, "val_unseen", num=2, out=out)
    assert blind["episodes"] == 2 and 0 <= blind["SR"] <= 100 and blind["NE"] >= 0
    assert len(out.read_text().splitlines()) == 2
    # a rerun on the same file must say so; --resume runs only what is missing and summarises all
    with pytest.raises(FileExistsError, match="--resume"):
        evaluate_in_world(world, forward_until_blocked, "val_unseen", num=2, out=out)
    first, second = out.read_text().splitlines()
    out.write_text(first + "\n" + second[: len(second) // 2])  # killed while writing the second record
    calls = []

    def counted(env, episode):
        calls.append(episode.episode_id)
        return forward_until_blocked(env, episode)

    resumed = evaluate_in_world(world, counted, "val_unseen", num=2, out=out, resume=True)
    assert resumed == blind and len(calls) == 1
    assert [json.loads(line)["episode_id"] for line in out.read_text().splitlines()] == [
        json.loads(first)["episode_id"], json.loads(second)["episode_id"]]
    assert evaluate_in_world(world, counted, "val_unseen", num=2, out=out, resume=True) == blind and len(calls) == 1
    with pytest.raises(ValueError, match="does not contain"):
        evaluate_in_world(world, counted, "val_unseen", num=1, out=out, resume=True)


def test_select_paths_takes_one_instruction_per_path_in_turn_and_ranges_agree():
    from adageovln.data.episodes import Episode, select_paths

    def ep(i, path):
        return Episode(str(i), path, "world/s", (0, 0, 0), (0, 0, 0, 1), (1, 0, 1), 3.0, [], "go")

    episodes = [ep(i, p) for i, p in enumerate([0, 0, 0, 1, 1, 1, 2, 2, 3, 3, 3])]
    def ids(chosen):
        return [e.episode_id for e in chosen]

    assert ids(select_paths(episodes, one_per_path=True)) == ["0", "4", "6", "8"]  # path i: episode i mod n
    assert ids(select_paths(episodes, (1, 3))) == ["3", "4", "5", "6", "7"]
    whole = ids(select_paths(episodes, one_per_path=True))
    assert ids(select_paths(episodes, (0, 2), True)) + ids(select_paths(episodes, (2, None), True)) == whole
    assert select_paths(episodes) == episodes


def test_a_larger_stop_radius_makes_the_oracle_stop_earlier_within_it(world, tmp_path):
    import numpy as np

    near = collect_in_world(world, "r2r", "train", tmp_path / "near")
    far = collect_in_world(world, "r2r", "train", tmp_path / "far", stop_radius=1.0)
    assert near.written == far.written == 2
    near_data, far_data = Trajectories(tmp_path / "near"), Trajectories(tmp_path / "far")
    env, episodes = world_env(world, "r2r", "train", render_depth=False)
    by_id = {e.episode_id: e for e in episodes}
    for a, b in zip(near_data.entries, far_data.entries, strict=True):
        assert b.step_labels()[-1] == 0 and b.num_frames < a.num_frames
        episode = by_id[b.extra["episode_ids"][0]]
        env.reset(episode)
        for action in b.step_labels()[:-1]:  # replay the far trajectory's moves
            env.step(action)
        offset = (np.asarray(env.position) - np.asarray(episode.goal_position))[[0, 2]]
        assert 0.25 < float(np.linalg.norm(offset)) <= 1.0
    env.close()
    with pytest.raises(ValueError, match="stop_radius"):
        collect_in_world(world, "r2r", "train", tmp_path / "bad", stop_radius=0.0)


def test_the_explorer_teacher_drives_to_the_goal_and_its_walk_replays_there(world, tmp_path):
    import numpy as np

    stats = collect_in_world(world, "r2r", "train", tmp_path / "explorer", teacher="explorer")
    route = collect_in_world(world, "r2r", "train", tmp_path / "route")
    assert stats.written == route.written == 2
    env, episodes = world_env(world, "r2r", "train", render_depth=False)
    by_id = {e.episode_id: e for e in episodes}
    for entry in Trajectories(tmp_path / "explorer").entries:
        labels = entry.step_labels()
        assert labels[-1] == 0 and 0 not in labels[:-1]
        episode = by_id[entry.extra["episode_ids"][0]]
        env.reset(episode)
        for action in labels[:-1]:
            env.step(action)
        assert float(np.linalg.norm((np.asarray(env.position) - np.asarray(episode.goal_position))[[0, 2]])) <= 0.25
    env.close()
    # mark-looks finds the frames after each look by replaying the walk, and refuses the route teacher's
    from adageovln.errors import DatasetError
    from adageovln.training.frame_weights import mark_looks

    counts = mark_looks([tmp_path / "explorer"], tmp_path / "looks", world, "train", weight=3.0, span=2)
    marked = Trajectories(tmp_path / "looks" / "explorer").entries
    assert counts["looks"] >= 1 and counts["frames"] == sum(sum(w != 1.0 for w in e.extra["frame_weights"]) for e in marked)
    assert all(set(e.extra["frame_weights"]) <= {1.0, 3.0} for e in marked)
    import json
    import shutil

    shutil.copytree(tmp_path / "explorer", tmp_path / "other" / "explorer")  # one label another teacher's
    annotations = tmp_path / "other" / "explorer" / "annotations.json"
    entries = json.loads(annotations.read_text())
    entries[0]["actions"][3] = 1 if entries[0]["actions"][3] != 1 else 2
    annotations.write_text(json.dumps(entries))
    with pytest.raises(DatasetError, match="explorer teacher answers .* at frame 2"):
        mark_looks([tmp_path / "other" / "explorer"], tmp_path / "other_looks", world, "train", weight=3.0)
    with pytest.raises(DatasetError, match="no such episode in .* r2r/val_unseen"):  # another split's episode ids
        mark_looks([tmp_path / "explorer"], tmp_path / "split_looks", world, "val_unseen", weight=3.0)
    with pytest.raises(ValueError, match="teacher must be one of"):
        collect_in_world(world, "r2r", "train", tmp_path / "bad", teacher="magic")
    with pytest.raises(ValueError, match="no teacher"):
        collect_in_world(world, "r2r", "train", tmp_path / "bad", mode="gt", teacher="explorer")


def test_relabel_stop_labels_every_frame_within_the_radius_and_keeps_the_frames(world, tmp_path):
    from adageovln.cli import main
    from adageovln.errors import DatasetError
    from adageovln.training.relabel import goal_distances, relabel_stop

    collect_in_world(world, "r2r", "train", tmp_path / "oracle")
    collected = json.loads((tmp_path / "oracle" / "annotations.json").read_text())
    fields = ("subgoal_rooms", "route_turns", "goal_distance_bins", "goal_in_view", "door_next")
    targets = [{k: e.pop(k) for k in fields} for e in collected]
    (tmp_path / "oracle" / "annotations.json").write_text(json.dumps(collected))  # as collected before the targets
    assert main(["relabel-stop", "--data", str(tmp_path / "oracle"), "--out", str(tmp_path / "r10"),
                 "--episodes", str(world), "--radius", "1.0"]) == 0
    source, relabelled = Trajectories(tmp_path / "oracle"), Trajectories(tmp_path / "r10")
    # relabelling writes the sub-goal targets from the recorded poses, as collection does
    assert [{k: e.extra[k] for k in fields} for e in relabelled.entries] == targets
    env, episodes = world_env(world, "r2r", "train", render_depth=False)
    by_id = {e.episode_id: e for e in episodes}
    changed = 0
    for a, b in zip(source.entries, relabelled.entries, strict=True):
        assert (a.id, a.num_frames, a.instructions) == (b.id, b.num_frames, b.instructions)
        for x, y in zip(relabelled.rgb(b.id, [0, b.num_frames - 1]), source.rgb(a.id, [0, a.num_frames - 1]), strict=True):
            assert (x == y).all()  # the same frames, through the links
        env.reset(by_id[a.extra["episode_ids"][0]])
        distances = [env.distance_to_goal()]
        for action in a.step_labels()[:-1]:
            env.step(action)
            distances.append(env.distance_to_goal())
        for old, new, d in zip(a.step_labels(), b.step_labels(), distances, strict=True):
            assert new == (0 if d < 1.0 else old)
            changed += new != old
        assert b.extra["original_actions"] == a.actions and b.extra["stop_relabel_radius"] == 1.0
        assert b.extra["executed_actions"] == a.step_labels()  # what the agent did, shown as dialogue answers
    assert changed > 0
    # DAgger data: the replay follows the executed actions, not the labels
    entry = source.entries[0]
    episode = by_id[entry.extra["episode_ids"][0]]
    moves = [3, 3, 1, 1, 2]
    dagger = type(entry)(entry.id, entry.video, entry.instructions, [-1, 1, 1, 1, 1, 1],
                         {**entry.extra, "executed_actions": [*moves, 1]})
    env.reset(episode)
    expected = [env.distance_to_goal()]
    for action in moves:
        env.step(action)
        expected.append(env.distance_to_goal())
    assert goal_distances(env, episode, dagger) == expected
    relabelled_entry, _ = relabel_stop(dagger, [5.0, 0.5, 5.0, 5.0, 5.0, 0.5], 1.0)
    assert relabelled_entry.step_labels() == [1, 0, 1, 1, 1, 0] and "final_label" not in relabelled_entry.extra
    # relabelling a relabelled entry starts from the labels before: radii do not stack
    wide, _ = relabel_stop(dagger, [5.0, 2.5, 0.5, 5.0, 2.5, 0.5], 3.0)
    assert wide.step_labels() == [1, 0, 0, 1, 0, 0]
    narrow, changed = relabel_stop(wide, [5.0, 2.5, 0.5, 5.0, 2.5, 0.5], 1.0)
    assert narrow.step_labels() == relabel_stop(dagger, [5.0, 2.5, 0.5, 5.0, 2.5, 0.5], 1.0)[0].step_labels()
    assert narrow.step_labels() == [1, 1, 0, 1, 1, 0] and changed == 1  # against the labels before any relabelling
    assert narrow.extra["executed_actions"] == [*moves, 1] and narrow.extra["original_actions"] == dagger.actions
    legacy = type(entry)(entry.id, entry.video, entry.instructions, wide.actions,
                         {k: v for k, v in wide.extra.items() if k != "original_labels"})
    with pytest.raises(DatasetError, match="did not keep its original labels.*source root"):
        relabel_stop(legacy, [5.0] * 6, 1.0)
    env.close()
    with pytest.raises(ValueError, match="radius"):
        relabel_stop(dagger, expected, 0.0)
    assert main(["relabel-stop", "--data", str(tmp_path / "oracle"), "--out", str(tmp_path / "x"),
                 "--episodes", str(world), "--split", "val_unseen", "--radius", "1.0"]) == 2  # not its split
    assert main(["relabel-stop", "--data", str(tmp_path / "oracle"), "--out", str(tmp_path / "oracle"),
                 "--episodes", str(world), "--radius", "1.0"]) == 2  # never over its source


def test_relabel_stop_in_view_labels_stop_only_where_the_frame_sees_the_goal(world, tmp_path, capsys):
    from adageovln.cli import main
    from adageovln.envs.world.goal_view import GoalView
    from adageovln.training.relabel import goal_distances, relabel_stop

    collect_in_world(world, "r2r", "train", tmp_path / "oracle")
    args = ["relabel-stop", "--data", str(tmp_path / "oracle"), "--episodes", str(world), "--radius", "3.0"]
    assert main([*args, "--out", str(tmp_path / "wide")]) == 0
    assert main([*args, "--out", str(tmp_path / "seen"), "--in-view", "2.0"]) == 0
    source, wide, seen = (Trajectories(tmp_path / name) for name in ("oracle", "wide", "seen"))
    env, episodes = world_env(world, "r2r", "train", render_depth=False)
    by_id = {e.episode_id: e for e in episodes}
    kept, cut = 0, 0
    for a, w, v in zip(source.entries, wide.entries, seen.entries, strict=True):
        episode = by_id[a.extra["episode_ids"][0]]
        view = GoalView(env.store.house(episode.scene_id), episode.goal_position)
        distances = goal_distances(env, episode, a)
        for i, (old, pose) in enumerate(zip(a.step_labels(), a.extra["poses"], strict=True)):
            sees = view.sees(pose[:3], pose[3], 2.0, env.camera.hfov_deg)
            assert v.step_labels()[i] == (0 if distances[i] < 3.0 and sees else old)
            assert w.step_labels()[i] == (0 if distances[i] < 3.0 else old)
            kept += v.step_labels()[i] == 0 and old != 0
            cut += w.step_labels()[i] == 0 and v.step_labels()[i] != 0
        assert v.extra["stop_relabel_in_view"] == 2.0 and "stop_relabel_in_view" not in w.extra
    assert kept > 0 and cut > 0  # it labels STOP where the goal is seen, and not where it is not
    with pytest.raises(ValueError, match="views"):
        relabel_stop(a, distances, 3.0, [True])
    no_poses = json.loads((tmp_path / "oracle" / "annotations.json").read_text())
    for e in no_poses:
        e.pop("poses")
    (tmp_path / "bare").mkdir()
    (tmp_path / "bare" / "annotations.json").write_text(json.dumps(no_poses))
    assert main([*args[:2], str(tmp_path / "bare"), *args[3:], "--out", str(tmp_path / "x"), "--in-view", "2.0"]) == 2
    assert "needs its per-frame poses" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "y"), "--in-view", "0"]) == 2
    assert "in_view must be > 0" in capsys.readouterr().err
    env.close()


@pytest.mark.parametrize("beta", [0.0, 0.5])
def test_dagger_saves_the_learners_features_as_cache_features_computes_them(world, tmp_path, beta):
    import torch

    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.training.feature_cache import FeatureCache, FeatureCacheConfig, build_feature_cache

    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 0.5})
    policy.save_pretrained(tmp_path / "learner")
    # with beta > 0 the learner is told the teacher's steps and streams their frames too
    stats = collect_in_world(world, "r2r", "train", tmp_path / "dagger", mode="dagger", policy=str(tmp_path / "learner"),
                             features=str(tmp_path / "saved"), limit=2, max_actions=6, beta=beta, seed=3)
    assert stats.written == 2
    data = Trajectories(tmp_path / "dagger")
    saved = FeatureCache(tmp_path / "saved")
    config = FeatureCacheConfig(depths=policy.fusion.config.depths, image_size=policy.processor.config.gfm_image_size)
    recomputed = build_feature_cache(policy.gfm, data, tmp_path / "recomputed", config, progress=False)
    assert saved.gfm_fingerprint == recomputed.gfm_fingerprint and saved.config == recomputed.config
    for entry in data.entries:
        got, want = saved.features(entry.id), recomputed.features(entry.id)
        for d in config.depths:
            assert got[d].shape[0] == entry.num_frames
            assert torch.allclose(got[d], want[d], atol=2e-3), (got[d] - want[d]).abs().max()
    # a kill after the annotations were written but before the features' shard was: the resumed
    # collection drives the trajectory whose features are missing again, and the cache is whole
    index_path = tmp_path / "saved" / "index.json"
    index = json.loads(index_path.read_text())
    lost = data.entries[1].id
    index.pop(lost)
    index_path.write_text(json.dumps(index))
    again = collect_in_world(world, "r2r", "train", tmp_path / "dagger", mode="dagger", policy=str(tmp_path / "learner"),
                             features=str(tmp_path / "saved"), limit=2, max_actions=6, beta=beta, seed=3)
    assert (again.written, again.skipped_existing) == (1, 1)
    assert [e.id for e in Trajectories(tmp_path / "dagger").entries] == [data.entries[0].id, lost]
    assert lost in FeatureCache(tmp_path / "saved")
    if beta > 0:  # a learner of k actions per call cannot be told single teacher steps
        AdaGeoVLNPolicy.from_preset("tiny", processor={"actions_per_call": 4}).save_pretrained(tmp_path / "chunked")
        with pytest.raises(ValueError, match="--beta 0.5"):
            collect_in_world(world, "r2r", "train", tmp_path / "mixed", mode="dagger", policy=str(tmp_path / "chunked"),
                             beta=beta, limit=1, max_actions=3)


def test_a_dagger_learner_of_k_actions_per_call_saves_the_features_of_every_frame(world, tmp_path):
    import math

    import torch

    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.training.feature_cache import FeatureCache, FeatureCacheConfig, build_feature_cache

    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 0.5}, processor={
        "prompt_mode": "dialogue", "window_turns": 2, "num_history": 2, "actions_per_call": 4})
    policy.save_pretrained(tmp_path / "learner")
    stats = collect_in_world(world, "r2r", "train", tmp_path / "dagger", mode="dagger", policy=str(tmp_path / "learner"),
                             features=str(tmp_path / "saved"), limit=1, max_actions=10, learner_stop_threshold=math.inf)
    assert stats.written == 1
    data = Trajectories(tmp_path / "dagger")
    entry = data.entries[0]
    assert entry.num_frames == 10  # calls at frames 0, 4 and 8, the seven between observed
    config = FeatureCacheConfig(depths=policy.fusion.config.depths, image_size=policy.processor.config.gfm_image_size)
    recomputed = build_feature_cache(policy.gfm, data, tmp_path / "recomputed", config, progress=False)
    got, want = FeatureCache(tmp_path / "saved").features(entry.id), recomputed.features(entry.id)
    for d in config.depths:
        assert got[d].shape[0] == 10 and torch.allclose(got[d], want[d], atol=2e-3), (got[d] - want[d]).abs().max()


def test_a_dagger_learner_that_never_stops_drives_to_the_action_cap(world, tmp_path):
    import math

    import torch

    from adageovln.policy import AdaGeoVLNPolicy

    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 0.5})
    policy.save_pretrained(tmp_path / "learner")  # under the argmax this learner answers STOP at its first step
    stats = collect_in_world(world, "r2r", "train", tmp_path / "dagger", mode="dagger", policy=str(tmp_path / "learner"),
                             limit=2, max_actions=7, learner_stop_threshold=math.inf)
    assert stats.written == 2
    for entry in Trajectories(tmp_path / "dagger").entries:
        executed = entry.extra["executed_actions"]
        assert len(executed) == entry.num_frames == 7 and STOP not in executed
    with pytest.raises(ValueError, match="--mode dagger"):
        collect_in_world(world, "r2r", "train", tmp_path / "oracle", learner_stop_threshold=math.inf, limit=1)


def test_the_dagger_learner_takes_the_agents_other_decision_rules(world, tmp_path, monkeypatch):
    import torch

    import adageovln.policy
    from adageovln.constants import MOVE_FORWARD
    from adageovln.policy import AdaGeoVLNPolicy, Agent

    torch.manual_seed(0)
    AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 0.5}).save_pretrained(tmp_path / "learner")
    made = []

    class Recorded(Agent):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(adageovln.policy, "Agent", Recorded)
    stats = collect_in_world(world, "r2r", "train", tmp_path / "dagger", mode="dagger", policy=str(tmp_path / "learner"),
                             limit=2, max_actions=12, learner_stop_after_forward=2, learner_turn_when_blocked=True)
    assert stats.written == 2 and len(made) == 1
    assert made[0].stop_after_forward == 2 and made[0].turn_when_blocked
    for entry in Trajectories(tmp_path / "dagger").entries:  # under the argmax it stops at its first step
        executed = entry.extra["executed_actions"]
        first_stop = executed.index(STOP) if STOP in executed else len(executed)
        assert first_stop > 0 and sum(a == MOVE_FORWARD for a in executed[:first_stop]) >= 2
    for rule in ({"learner_stop_after_forward": 3}, {"learner_turn_when_blocked": True}):
        with pytest.raises(ValueError, match="--mode dagger"):
            collect_in_world(world, "r2r", "train", tmp_path / "oracle", limit=1, **rule)
