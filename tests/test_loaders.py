"""R2R-CE / RxR-CE loaders: layouts, filters, round trips and clear errors."""

import gzip
import json

import pytest

from adageovln.data.episodes import (
    Episode,
    GroundTruth,
    find_episode_file,
    find_gt_file,
    load_episodes,
    load_gt,
    write_episodes,
    write_gt,
)

VOCAB = {"word_list": ["<PAD>", "<UNK>", "go"]}


def _ep(eid, dataset="r2r", language=None, role=None):
    instruction = {"instruction_text": f"go to {eid}"}
    info = {"geodesic_distance": 4.5}
    if dataset == "rxr":
        instruction.update({"language": language, "instruction_id": eid})
        info = {"role": role}
    return Episode(str(eid), "3", "world/train_0001_s0", (1.0, 0.0, 2.0), (0.0, 0.38, 0.0, 0.92), (4.0, 0.0, 2.5),
                   3.0, [(1.0, 0.0, 2.0), (4.0, 0.0, 2.5)], instruction["instruction_text"], instruction, info, dataset)


def test_r2r_round_trip_in_vlnce_and_streamvln_layouts(tmp_path):
    eps = [_ep(1), _ep(2)]
    write_episodes(tmp_path / "vlnce" / "val_seen" / "val_seen.json.gz", eps, VOCAB)
    write_episodes(tmp_path / "datasets" / "r2r" / "val_seen" / "val_seen.json.gz", eps, VOCAB)
    for root in (tmp_path / "vlnce", tmp_path / "datasets"):
        loaded = load_episodes(root, "r2r", "val_seen")
        assert [e.episode_id for e in loaded] == ["1", "2"]
        a, b = loaded[0], eps[0]
        assert (a.start_position, a.start_rotation, a.goal_position, a.goal_radius, a.reference_path) == (
            b.start_position, b.start_rotation, b.goal_position, b.goal_radius, b.reference_path)
        assert a.instruction_text == "go to 1" and a.info["geodesic_distance"] == 4.5 and a.split == "val_seen"


def test_rxr_role_and_language_filters(tmp_path):
    guide = [_ep(1, "rxr", "en-US", "guide"), _ep(2, "rxr", "hi-IN", "guide"), _ep(3, "rxr", "en-IN", "guide")]
    follower = [_ep(4, "rxr", "en-US", "follower")]
    write_episodes(tmp_path / "rxr" / "val_unseen" / "val_unseen_guide.json.gz", guide)
    write_episodes(tmp_path / "rxr" / "val_unseen" / "val_unseen_follower.json.gz", follower)
    assert [e.episode_id for e in load_episodes(tmp_path, "rxr", "val_unseen")] == ["1", "3"]  # English guide
    assert len(load_episodes(tmp_path, "rxr", "val_unseen", languages=("*",))) == 3
    both = load_episodes(tmp_path, "rxr", "val_unseen", roles=("*",), languages=("en-US",))
    assert [e.episode_id for e in both] == ["1", "4"] and both[1].role == "follower"
    single = load_episodes(tmp_path / "rxr" / "val_unseen" / "val_unseen_guide.json.gz")
    assert single[0].dataset == "rxr"  # no vocab -> RxR


def test_internnav_english_only_file_is_found(tmp_path):
    write_episodes(tmp_path / "val_unseen" / "val_unseen_guide_en.json.gz", [_ep(1, "rxr", "en-US", "guide")])
    assert find_episode_file(tmp_path, "rxr", "val_unseen").name == "val_unseen_guide_en.json.gz"


def test_gt_round_trip(tmp_path):
    path = tmp_path / "val_seen" / "val_seen_gt.json.gz"
    write_gt(path, {"1": GroundTruth([(0.0, 0.0, 0.0), (0.25, 0.0, 0.0)], [1, 0], 1)})
    assert find_gt_file(tmp_path / "val_seen" / "val_seen.json.gz") == path
    gt = load_gt(path)
    assert gt["1"].locations[1] == (0.25, 0.0, 0.0) and gt["1"].actions == [1, 0] and gt["1"].forward_steps == 1


def _write_raw(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump(data, f)


def test_errors_name_the_file_and_field(tmp_path):
    with pytest.raises(FileNotFoundError, match="val_unseen.json.gz"):
        load_episodes(tmp_path, "r2r", "val_unseen")
    bad = tmp_path / "bad.json.gz"
    _write_raw(bad, {"episodes": [{"episode_id": 1}], "instruction_vocab": VOCAB})
    with pytest.raises(ValueError, match=r"bad.json.gz.*'start_position'"):
        load_episodes(bad)
    record = _ep(1).to_json()
    del record["goals"][0]["position"]
    _write_raw(bad, {"episodes": [record], "instruction_vocab": VOCAB})
    with pytest.raises(ValueError, match="'goals'"):
        load_episodes(bad)
    _write_raw(bad, {"episodes": [_ep(1).to_json()]})
    with pytest.raises(ValueError, match="instruction_vocab"):
        load_episodes(bad, dataset="r2r")
    _write_raw(bad, {"1": {"actions": [0]}})
    with pytest.raises(ValueError, match="'locations'"):
        load_gt(bad)
    (tmp_path / "junk.json.gz").write_bytes(b"not gzip")
    with pytest.raises(ValueError, match="junk.json.gz"):
        load_gt(tmp_path / "junk.json.gz")
    with pytest.raises(ValueError, match="pass dataset"):
        load_episodes(tmp_path)
