"""`world build`: datasets, oracle, gt files and their agreement with the env and the metrics."""

import json

import numpy as np
import pytest

from adageovln.cli import main
from adageovln.data.episodes import find_episode_file, find_gt_file, load_episodes, load_gt
from adageovln.envs.world.build import SplitSizes, WorldBuildConfig, build_world, tokenize
from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
from adageovln.envs.world.oracle import rollout
from adageovln.evaluation.metrics import metrics_from_record


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("world")
    cfg = WorldBuildConfig(train_houses=2, val_unseen_houses=1, r2r_paths=SplitSizes(6, 2, 2),
                           rxr_paths=SplitSizes(3, 1, 2), r2r_instructions_per_path=2)
    summary = build_world(out, cfg, progress=False)
    return out, summary


def test_layout_and_counts(world):
    out, summary = world
    for split in ("train", "val_seen", "val_unseen"):
        r2r = find_episode_file(out, "r2r", split)
        rxr = find_episode_file(out, "rxr", split, "guide")
        assert r2r == out / "r2r" / split / f"{split}.json.gz"
        assert rxr == out / "rxr" / split / f"{split}_guide.json.gz"
        assert find_gt_file(r2r).exists() and find_gt_file(rxr).exists()
    assert summary["datasets"]["r2r/train"]["episodes"] == 2 * summary["datasets"]["r2r/train"]["paths"]
    assert summary["datasets"]["r2r/train"]["paths"] == 6
    from adageovln.config import load_config

    cfg = load_config(WorldBuildConfig, out / "config.json")
    assert cfg.train_houses == 2 and cfg.rxr_paths == SplitSizes(3, 1, 2)


def test_splits_use_the_right_houses(world):
    out, _ = world
    scenes = {s: {e.scene_id for e in load_episodes(out, "r2r", s)} for s in ("train", "val_seen", "val_unseen")}
    assert scenes["val_seen"] <= scenes["train"]
    assert not scenes["val_unseen"] & scenes["train"]
    train = {(e.start_position, e.goal_position) for e in load_episodes(out, "r2r", "train")}
    seen = {(e.start_position, e.goal_position) for e in load_episodes(out, "r2r", "val_seen")}
    assert not train & seen


def test_r2r_file_fields_and_vocab(world):
    out, _ = world
    import gzip

    with gzip.open(out / "r2r" / "train" / "train.json.gz", "rt") as f:
        data = json.load(f)
    vocab = data["instruction_vocab"]["word_list"]
    ep = data["episodes"][0]
    assert isinstance(ep["episode_id"], int) and ep["goals"][0]["radius"] == 3.0
    assert ep["info"]["geodesic_distance"] > 0
    assert [vocab[i] for i in ep["instruction"]["instruction_tokens"]] == tokenize(ep["instruction"]["instruction_text"])
    with gzip.open(out / "rxr" / "train" / "train_guide.json.gz", "rt") as f:
        rxr = json.load(f)
    assert "instruction_vocab" not in rxr
    assert rxr["episodes"][0]["instruction"]["language"] == "en-US" and rxr["episodes"][0]["info"]["role"] == "guide"


def test_instructions_are_grounded_and_sized(world):
    out, _ = world
    from adageovln.envs.world.scenes import SceneStore

    store = SceneStore(out / "scenes")
    r2r = load_episodes(out, "r2r", "train")
    rxr = load_episodes(out, "rxr", "train")
    for e in r2r:
        words = e.instruction_text.split()
        assert 6 <= len(words) <= 45
        house = store.house(e.scene_id)
        goal_room = house.rooms[house.room_at(e.goal_position[0], e.goal_position[2])]
        names = {o.phrase() for o in house.objects}
        text = e.instruction_text.lower()
        # the goal is named by a landmark of the house or by a room type
        assert any(n.lower() in text for n in names) or goal_room.type.split()[0] in text or "room" in text
    assert np.mean([len(e.instruction_text.split()) for e in rxr]) > 1.5 * np.mean([len(e.instruction_text.split()) for e in r2r])


def test_oracle_on_reference_path_succeeds_on_every_episode(world):
    out, _ = world
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=out / "scenes")
    for split in ("train", "val_seen", "val_unseen"):
        for e in load_episodes(out, "r2r", split):
            _, _, info = rollout(env, e)
            assert info["metrics"]["success"] == 1.0
            assert info["metrics"]["spl"] >= 0.9
            assert info["metrics"]["distance_to_goal"] <= 0.5


def test_gt_replays_exactly_and_matches_offline_metrics(world):
    out, _ = world
    for kind, stem in (("r2r", "val_unseen"), ("rxr", "val_unseen_guide")):
        gt = load_gt(out / kind / "val_unseen" / f"{stem}_gt.json.gz")
        env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=out / "scenes", gt=gt)
        for e in load_episodes(out, kind, "val_unseen"):
            g = gt[e.episode_id]
            assert g.actions[-1] == 0 and g.forward_steps == g.actions.count(1)
            env.reset(e)
            locations = [env.position.tolist()]
            info = {}
            for a in g.actions:
                _, done, info = env.step(a)
                locations.append(env.position.tolist())
            assert done
            assert np.allclose(locations, g.locations)
            m = info["metrics"]
            assert m["success"] == 1.0 and m["ndtw"] == pytest.approx(1.0)
            assert metrics_from_record(json.loads(json.dumps(info["trajectory"])), g.locations) == pytest.approx(m)


def test_cli_world_build_and_metrics(tmp_path, world, capsys):
    out, _ = world
    rc = main(["world", "build", "--out", str(tmp_path / "w"), "--train-houses", "1", "--val-unseen-houses", "1",
               "--r2r-train-paths", "2", "--r2r-val-seen-paths", "1", "--r2r-val-unseen-paths", "1",
               "--rxr-train-paths", "1", "--rxr-val-seen-paths", "1", "--rxr-val-unseen-paths", "1", "--quiet"])
    assert rc == 0 and (tmp_path / "w" / "r2r" / "train" / "train.json.gz").exists()
    # offline recomputation of a saved run
    gt = load_gt(out / "r2r" / "val_seen" / "val_seen_gt.json.gz")
    env = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=out / "scenes", gt=gt)
    lines, live = [], []
    for e in load_episodes(out, "r2r", "val_seen"):
        _, _, info = rollout(env, e)
        lines.append(json.dumps(info["trajectory"]))
        live.append(info["metrics"])
    traj = tmp_path / "traj.jsonl"
    traj.write_text("\n".join(lines) + "\n")
    capsys.readouterr()
    rc = main(["metrics", "--trajectories", str(traj), "--gt", str(out / "r2r" / "val_seen" / "val_seen_gt.json.gz"),
               "--out", str(tmp_path / "m.json")])
    assert rc == 0
    result = json.loads((tmp_path / "m.json").read_text())
    assert result["summary"]["mean"]["spl"] == pytest.approx(np.mean([m["spl"] for m in live]))
    assert result["summary"]["mean"]["ndtw"] == pytest.approx(np.mean([m["ndtw"] for m in live]))
    assert "success" in capsys.readouterr().out


def test_the_evaluation_split_folder_is_named_after_the_generator_and_the_build_config(monkeypatch):
    from adageovln.envs.world import generator
    from adageovln.evaluation.world_data import split_build_config, split_folder_name

    cfg = split_build_config("r2r", "val_unseen")
    name = split_folder_name("r2r", "val_unseen", cfg)
    assert name.startswith(f"r2r_val_unseen_g{generator.GENERATOR_VERSION}_")
    assert split_folder_name("r2r", "val_unseen", split_build_config("r2r", "val_unseen")) == name
    assert cfg.train_houses == 1 and cfg.r2r_paths.train == 0 and cfg.rxr_paths.val_unseen == 0
    changed = split_build_config("r2r", "val_unseen")
    changed.val_unseen_houses += 1
    assert split_folder_name("r2r", "val_unseen", changed) != name
    monkeypatch.setattr(generator, "GENERATOR_VERSION", generator.GENERATOR_VERSION + 1)
    assert split_folder_name("r2r", "val_unseen", cfg) != name


def test_a_house_index_the_generator_cannot_connect_is_skipped_for_the_next(tmp_path, monkeypatch):
    from adageovln.envs.world import scenes
    from adageovln.envs.world.generator import UnconnectedLayout

    real = scenes.generate_house

    def generate(group, index, seed, config=None):
        if group == "train" and index == 1:
            raise UnconnectedLayout(f"house {group}_{index}: not connected")
        return real(group, index, seed, config)

    monkeypatch.setattr(scenes, "generate_house", generate)
    cfg = WorldBuildConfig(train_houses=2, val_unseen_houses=1, r2r_paths=SplitSizes(4, 0, 1),
                           rxr_paths=SplitSizes(0, 0, 0), r2r_instructions_per_path=1)
    summary = build_world(tmp_path, cfg, progress=False)
    assert summary["houses"] == {"train": 2, "val_unseen": 1}
    assert summary["unconnected_indices"] == {"train": [1], "val_unseen": []}
    assert sorted(p.stem for p in (tmp_path / "scenes").glob("*.json")) == [
        "train_0000_s0", "train_0002_s0", "val_unseen_0000_s0"]
    scenes_used = {e.scene_id for e in load_episodes(find_episode_file(tmp_path, "r2r", "train"))}
    assert scenes_used == {"world/train_0000_s0", "world/train_0002_s0"}


def test_a_house_config_the_generator_seldom_connects_is_refused(tmp_path, monkeypatch):
    from adageovln.envs.world import scenes
    from adageovln.envs.world.generator import UnconnectedLayout

    def never(group, index, seed, config=None):
        raise UnconnectedLayout("not connected")

    monkeypatch.setattr(scenes, "generate_house", never)
    cfg = WorldBuildConfig(train_houses=1, val_unseen_houses=1, r2r_paths=SplitSizes(1, 0, 1),
                           rxr_paths=SplitSizes(0, 0, 0))
    with pytest.raises(ValueError, match="connected only 0 of train houses"):
        build_world(tmp_path, cfg, progress=False)
