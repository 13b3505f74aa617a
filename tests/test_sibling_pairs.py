"""The sibling-pair diagnostic: at the step where a path and its sibling part, only the words differ."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from adageovln.data.trajectories import Trajectories
from adageovln.envs.world.build import SplitSizes, WorldBuildConfig, build_world
from adageovln.envs.world.sibling_ids import parting_step, sibling_key, source_key
from adageovln.envs.world.siblings import build_siblings
from adageovln.errors import DatasetError
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.training.collection import collect_in_world
from adageovln.training.sft import LogitsCapture, evenly_spaced_indices, turn_action_scores
from adageovln.training.sibling_pairs import (
    match_pair_scores,
    pair_metrics,
    parting_bucket,
    sibling_pair_scores,
    sibling_pairs,
)
from adageovln.training.step_samples import StepSamples

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_parting_step():
    assert parting_step([1, 2, 3, 0], [1, 2, 1, 1, 0]) == 2
    assert parting_step([3, 1], [1, 1]) == 0
    assert parting_step([1, 2], [1, 2, 3]) is None


def test_sibling_key():
    assert sibling_key("train_0003_r2r_000012") == "train_0003_r2r_1000012"
    assert sibling_key("r2r_12") is None and sibling_key("train_0003_r2r_x") is None
    assert source_key("train_0003_r2r_1000012") == "train_0003_r2r_000012"
    assert source_key("train_0003_r2r_000012") is None and source_key("r2r_1000012") is None


def test_pair_metrics_blind_perfect_and_errors():
    labels = torch.tensor([[1, 2], [3, 1], [0, 2]])
    scores = torch.randn(3, 4)
    blind = pair_metrics(scores, scores, labels)
    assert blind["pair_accuracy"] == 0.0 and blind["log_ratio"] == 0.0 and blind["l1"] == 0.0
    assert blind["accuracy"] <= 0.5 and blind["samples"] == 3.0
    own = torch.nn.functional.one_hot(labels[:, 0], 4).float() * 5
    other = torch.nn.functional.one_hot(labels[:, 1], 4).float() * 5
    reader = pair_metrics(own, other, labels)
    assert reader["pair_accuracy"] == 1.0 and reader["accuracy"] == 1.0
    assert reader["log_ratio"] == pytest.approx(5.0)
    assert reader["l1"] == pytest.approx(2 * (np.exp(5) - 1) / (np.exp(5) + 3))
    swapped = pair_metrics(other, own, labels)  # the words pull the wrong way
    assert swapped["pair_accuracy"] == 0.0 and swapped["log_ratio"] == pytest.approx(-5.0)
    with pytest.raises(ValueError, match="two different labels"):
        pair_metrics(scores[:1], scores[:1], torch.tensor([[2, 2]]))


@pytest.fixture(scope="module")
def pair_world(tmp_path_factory):
    """A 2-house world, siblings of its 6 train paths, oracle trajectories of both."""
    base = tmp_path_factory.mktemp("pairs")
    world = base / "w"
    build_world(world, WorldBuildConfig(train_houses=2, val_unseen_houses=0, r2r_paths=SplitSizes(6, 0, 0),
                                        rxr_paths=SplitSizes(0, 0, 0), r2r_instructions_per_path=2), progress=False)
    build_siblings(world, "train", seed=3, progress=False)
    collect_in_world(world, "r2r", "train", base / "src", max_actions=150)
    collect_in_world(world, "r2r", "train_siblings", base / "sib", max_actions=150)
    return base


def _policy(corpus):
    torch.manual_seed(0)
    return AdaGeoVLNPolicy.from_preset(
        "tiny", processor={"prompt_mode": "dialogue", "window_turns": 4, "num_history": 1},
        fusion={"scale_init": 0.5}, corpus=corpus,
    )


def test_pairs_show_the_same_frames_until_they_part(pair_world):
    sources, siblings = Trajectories(pair_world / "src"), Trajectories(pair_world / "sib")
    pairs = sibling_pairs(sources, siblings)
    assert pairs, "the tiny world's siblings should part from their sources"
    for j, k, step in pairs:
        a, b = sources.entry(j).step_labels(), siblings.entry(k).step_labels()
        assert a[:step] == b[:step] and a[step] != b[step]
        for x, y in zip(sources.rgb(j, list(range(step + 1))), siblings.rgb(k, list(range(step + 1)))):
            assert np.array_equal(x, y)


def test_scores_equal_the_siblings_own_sample_at_the_parting_step(pair_world):
    sources, siblings = Trajectories(pair_world / "src"), Trajectories(pair_world / "sib")
    corpus = [t for root in (sources, siblings) for e in root.entries for t in e.instructions]
    policy = _policy(corpus)
    capture = LogitsCapture(policy.vlm.lm_head)
    first_tokens = torch.tensor([p[0] for p in policy.processor.action_pieces(0)])

    def scores_at(samples, j, step, text):
        start = step - step % 4
        index = samples.index.index((j, start))
        batch = policy.make_batch([{**samples.example(index, index), "instruction": text}])
        with torch.no_grad():
            policy(batch)
        return turn_action_scores(capture.logits, batch["answer_turns"], first_tokens)[step - start]

    source_samples, sibling_samples = StepSamples(sources, policy), StepSamples(siblings, policy)
    for j, k, step in sibling_pairs(sources, siblings)[:2]:
        text = siblings.entry(k).instructions[0]
        assert torch.allclose(scores_at(source_samples, j, step, text), scores_at(sibling_samples, k, step, text), atol=1e-5)
    capture.close()
    result = sibling_pair_scores(policy, pair_world / "src", pair_world / "sib", max_pairs=3)
    assert result["pairs"] == min(3, len(sibling_pairs(sources, siblings))) and result["samples"] == 2 * result["pairs"]
    assert 0 < result["l1"] <= 2 and 0 <= result["pair_accuracy"] <= result["accuracy"] <= 1
    buckets = result["by_parting"]
    assert buckets and sum(b["pairs"] for b in buckets.values()) == result["pairs"]
    assert sum(b["samples"] for b in buckets.values()) == result["samples"]
    weighted_l1 = sum(b["l1"] * b["samples"] for b in buckets.values()) / result["samples"]
    assert weighted_l1 == pytest.approx(result["l1"], rel=1e-9)


def test_parting_buckets():
    assert [parting_bucket(s, 4) for s in (0, 1, 3, 4, 9)] == ["step_0", "first_window", "first_window",
                                                               "later_windows", "later_windows"]
    assert [parting_bucket(s, 1) for s in (0, 1, 5)] == ["step_0", "later_windows", "later_windows"]


def _siblings_with_their_sources_words(pair_world, folder):
    """The siblings' root rewritten into `folder` with every sibling reading its source's
    instructions: the two inputs of each pair are identical, so nothing can part them."""
    words = {sibling_key(e.id): e.instructions for e in Trajectories(pair_world / "src").entries}
    annotations = json.loads((pair_world / "sib" / "annotations.json").read_text())
    for entry in annotations:
        entry["instructions"] = words[entry["id"]]
    folder.mkdir()
    (folder / "annotations.json").write_text(json.dumps(annotations))
    (folder / "images").symlink_to(pair_world / "sib" / "images")
    return folder


def test_the_same_words_give_a_blind_score(pair_world, tmp_path):
    sources = Trajectories(pair_world / "src")
    same = _siblings_with_their_sources_words(pair_world, tmp_path / "same")
    corpus = [t for e in sources.entries for t in e.instructions]
    result = sibling_pair_scores(_policy(corpus), pair_world / "src", same, max_pairs=2)
    assert result["pair_accuracy"] == 0.0 and result["log_ratio"] == 0.0 and result["l1"] == 0.0


def test_the_match_head_is_scored_past_the_parting_and_blind_to_equal_words(pair_world, tmp_path):
    sources, siblings = Trajectories(pair_world / "src"), Trajectories(pair_world / "sib")
    corpus = [t for root in (sources, siblings) for e in root.entries for t in e.instructions]
    policy = _policy(corpus)
    with pytest.raises(ValueError, match="no instruction-match head"):
        match_pair_scores(policy, pair_world / "src", pair_world / "sib")
    policy.add_match_head()
    result = match_pair_scores(policy, pair_world / "src", pair_world / "sib", delay=1, max_pairs=3)
    pairs = [sibling_pairs(sources, siblings)[i] for i in evenly_spaced_indices(len(sibling_pairs(sources, siblings)), 3)]
    assert result["pairs"] == len(pairs)
    assert result["turns"] == sum(sources.entry(j).num_frames - (step + 1) for j, _, step in pairs)
    assert sum(result[w]["turns"] for w in ("first_window", "later_windows") if w in result) == result["turns"]
    assert 0 <= result["pair_accuracy"] <= 1 and result["ce"] > 0
    same = _siblings_with_their_sources_words(pair_world, tmp_path / "same")  # the head cannot part the copies
    blind = match_pair_scores(policy, pair_world / "src", same, delay=1, max_pairs=3)
    assert blind["pair_accuracy"] == 0.5 and blind["own_accuracy"] + blind["other_accuracy"] == pytest.approx(1.0)
    with pytest.raises(DatasetError, match="lower the delay"):
        match_pair_scores(policy, pair_world / "src", pair_world / "sib", delay=10_000)


def test_no_pairs_is_an_error(pair_world):
    with pytest.raises(DatasetError, match="no trajectory is the sibling"):
        sibling_pair_scores(None, pair_world / "sib", pair_world / "sib")


def test_validate_sft_prints_and_writes_the_pair_scores(pair_world, tmp_path, capsys):
    from adageovln.cli import main

    sources = Trajectories(pair_world / "src")
    _policy([t for e in sources.entries for t in e.instructions]).save_pretrained(tmp_path / "p")
    out = tmp_path / "v.json"
    assert main(["validate-sft", "--policy", str(tmp_path / "p"), "--data", str(pair_world / "src"), "--max-samples", "4",
                 "--sibling-pairs", str(pair_world / "sib"), "--max-pairs", "2", "--out", str(out)]) == 0
    pairs = json.loads(out.read_text())["sibling_pairs"]
    assert pairs["pairs"] == 2.0 and pairs["samples"] == 4.0
    printed = capsys.readouterr().out
    assert f"pair_accuracy {pairs['pair_accuracy']:.4g}" in printed
    for bucket, scores in pairs["by_parting"].items():
        assert f"parting {bucket}: pairs {scores['pairs']:.4g}" in printed
    assert "instruction match" not in printed  # the policy has no match head


def test_validate_sft_scores_a_match_head_on_the_pairs(pair_world, tmp_path, capsys):
    from adageovln.cli import main

    sources = Trajectories(pair_world / "src")
    policy = _policy([t for e in sources.entries for t in e.instructions])
    policy.add_match_head()
    policy.save_pretrained(tmp_path / "p")
    out = tmp_path / "v.json"
    assert main(["validate-sft", "--policy", str(tmp_path / "p"), "--data", str(pair_world / "src"), "--max-samples", "4",
                 "--sibling-pairs", str(pair_world / "sib"), "--max-pairs", "2", "--match-delay", "1",
                 "--out", str(out)]) == 0
    match = json.loads(out.read_text())["match_pairs"]
    assert match["pairs"] == 2.0 and match["turns"] > 0
    assert f"instruction match (blind: pair accuracy 0.5, ce 0.693): pairs 2 turns {match['turns']:.4g}" \
        in capsys.readouterr().out


def test_mark_partings_weights_both_sides_of_each_pair_and_nothing_else(pair_world, tmp_path):
    from adageovln.training.sibling_pairs import mark_partings

    sources, siblings = Trajectories(pair_world / "src"), Trajectories(pair_world / "sib")
    pairs = sibling_pairs(sources, siblings)
    result = mark_partings([pair_world / "src"], pair_world / "sib", tmp_path / "w", weight=4.0, span=2)
    marked_src, marked_sib = Trajectories(tmp_path / "w" / "src"), Trajectories(tmp_path / "w" / "sib")
    assert result["pairs"] == len(pairs)
    paired = {j for j, _, _ in pairs}
    expected_frames = 0
    for j, k, step in pairs:
        for root, index in ((marked_src, j), (marked_sib, k)):
            entry = root.entry(index)
            weights = entry.extra["frame_weights"]
            hot = list(range(step, min(step + 2, entry.num_frames)))
            expected_frames += len(hot)
            assert [f for f, w in enumerate(weights) if w != 1.0] == hot and all(weights[f] == 4.0 for f in hot)
            assert np.array_equal(root.rgb(index, [0])[0], (sources if root is marked_src else siblings).rgb(index, [0])[0])
    assert result["frames"] == expected_frames
    for j, entry in enumerate(marked_src.entries):
        assert entry.id == sources.entry(j).id and entry.actions == sources.entry(j).actions
        assert ("frame_weights" in entry.extra) == (j in paired)
    with pytest.raises(ValueError, match="names repeat"):
        mark_partings([pair_world / "sib"], pair_world / "sib", tmp_path / "x", weight=2.0)
    with pytest.raises(ValueError, match="weight > 0"):
        mark_partings([pair_world / "src"], pair_world / "sib", tmp_path / "x", weight=0.0)
    from adageovln.errors import RunFolderError

    with pytest.raises(RunFolderError, match="source root itself"):
        mark_partings([pair_world / "src"], pair_world / "sib", pair_world, weight=2.0)
