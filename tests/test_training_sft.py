"""Policy SFT: a step lowers the loss, the GFM never changes, the feature cache equals streaming,
per-action accuracy, vision freezing."""

from __future__ import annotations

import math

import pytest
import torch

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import Trajectories
from adageovln.training.feature_cache import FeatureCache, FeatureCacheConfig, build_feature_cache
from adageovln.training.loop import LoopConfig, OptimConfig
from adageovln.training.sft import SFTTask, sft_preset, train_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("sft_data")
    write_synthetic(root, num_trajectories=3, frames=5, size=64)
    return root


def _config(data, **loop):
    config = sft_preset("tiny")
    config.data = str(data)
    config.fusion = {"scale_init": 0.5}
    config.loop = LoopConfig(**{"max_steps": 3, "global_batch": 4, "save_every": 0, "log_every": 1, **loop})
    return config


def test_one_step_lowers_the_loss_on_a_fixed_batch(data):
    task = SFTTask(_config(data))
    policy = task.policy.train()
    opt = torch.optim.AdamW(task.parameters(), lr=1e-3)
    indices, positions = [0, 3, 7, 12], [0, 1, 2, 3]
    loss, _ = task.micro_loss(policy, indices, positions)
    count = task.units(indices, positions)
    (loss / count).backward()
    opt.step()
    with torch.no_grad():
        after, _ = task.micro_loss(policy, indices, positions)
    assert float(after) / count < float(loss.detach()) / count


def test_gfm_is_frozen_outside_the_optimizer_and_unchanged_by_training(data, tmp_path):
    config = _config(data)
    task = SFTTask(config)
    gfm = task.policy.gfm
    before = {k: v.clone() for k, v in gfm.state_dict().items()}
    trainable = {id(p) for p in task.parameters()}
    assert not trainable & {id(p) for p in gfm.parameters()}
    fusion_before = [p.detach().clone() for p in task.policy.fusion.parameters()]
    train_policy(config, tmp_path / "run", policy=task.policy, log=lambda m: None)
    assert all(torch.equal(before[k], v) for k, v in gfm.state_dict().items())
    assert not gfm.training
    assert any(not torch.equal(a, b) for a, b in zip(fusion_before, task.policy.fusion.parameters()))
    assert (tmp_path / "run" / "final" / "gfm" / "model.safetensors").is_file()


def test_freeze_vision_keeps_the_vision_tower_out_of_the_optimizer(data):
    config = _config(data)
    config.freeze_vision = True
    task = SFTTask(config)
    vision = {id(p) for p in task.policy.vlm.model.visual.parameters()}
    trainable = {id(p) for p in task.parameters()}
    assert vision and not vision & trainable
    assert {id(p) for p in task.policy.fusion.parameters()} <= trainable


def test_cached_features_equal_streaming_and_the_cache_resumes(data, tmp_path):
    task = SFTTask(_config(data))
    policy = task.policy
    trajectories = Trajectories(data)
    config = FeatureCacheConfig(depths=policy.fusion.config.depths, image_size=policy.processor.config.gfm_image_size,
                                dtype="float32", shard_size=2)
    partial = Trajectories(data)
    partial.entries = partial.entries[:1]  # an interrupted build: one shard written
    build_feature_cache(policy.gfm, partial, tmp_path / "cache", config, progress=False)
    assert len(FeatureCache(tmp_path / "cache").index) == 1
    cache = build_feature_cache(policy.gfm, trajectories, tmp_path / "cache", config, progress=False)
    assert set(cache.index) == {e.id for e in trajectories.entries}
    assert len(set(cache.index.values())) == 2  # the first shard was kept, the rest added
    cached = SFTTask(_config(data), policy=policy)
    cached.samples.parts[0].cache = cache
    for index in (4, 9):
        streamed = task.samples.example(index, 0)["geometry"]
        from_cache = cached.samples.example(index, 0)["geometry"]
        for d in streamed:
            assert torch.allclose(streamed[d], from_cache[d], atol=1e-5), d
    other = FeatureCacheConfig(depths=(23,), image_size=config.image_size)
    with pytest.raises(ValueError, match="another GFM or config"):
        build_feature_cache(policy.gfm, trajectories, tmp_path / "cache", other, progress=False)


def test_an_interrupted_cache_build_keeps_the_trajectories_it_computed(data, tmp_path, monkeypatch):
    from adageovln.training import feature_cache

    policy = SFTTask(_config(data)).policy
    config = FeatureCacheConfig(depths=policy.fusion.config.depths, image_size=policy.processor.config.gfm_image_size,
                                shard_size=16)
    computed = []

    def compute_once_then_interrupt(gfm, frames, config):
        if computed:
            raise KeyboardInterrupt
        computed.append(real_features(gfm, frames, config))
        return computed[-1]

    real_features = feature_cache.trajectory_features
    monkeypatch.setattr(feature_cache, "trajectory_features", compute_once_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        build_feature_cache(policy.gfm, Trajectories(data), tmp_path / "cache", config, progress=False)
    assert list(FeatureCache(tmp_path / "cache").index) == [Trajectories(data).entries[0].id]  # under one shard


def test_several_data_roots_train_as_one_sample_index_with_their_own_caches(data, tmp_path):
    write_synthetic(tmp_path / "more", num_trajectories=2, frames=4, size=64, seed=1)
    single = SFTTask(_config(data))
    policy = single.policy
    size = policy.processor.config.gfm_image_size
    cache = build_feature_cache(policy.gfm, Trajectories(tmp_path / "more"), tmp_path / "more_cache",
                                FeatureCacheConfig(depths=policy.fusion.config.depths, image_size=size), progress=False)
    config = _config(data)
    config.data, config.cache = [str(data), str(tmp_path / "more")], [None, str(cache.folder)]
    both = SFTTask(config, policy=policy)
    first = len(single.samples)
    assert first == 15 and len(both.samples) == first + 8
    more_config = _config(tmp_path / "more")
    more_config.cache = str(cache.folder)
    more = SFTTask(more_config, policy=policy)
    for index in (0, first - 1, first, first + 7):
        part, local = (single, index) if index < first else (more, index - first)
        assert both.samples.actions(index) == part.samples.actions(local)
        a, b = both.samples.example(index, 5), part.samples.example(local, 5)
        assert a["instruction"] == b["instruction"] and torch.equal(a["pixel_values"], b["pixel_values"])
        assert a["geometry"].keys() == b["geometry"].keys()
        assert all(torch.equal(a["geometry"][d], b["geometry"][d]) for d in a["geometry"])
    with pytest.raises(IndexError, match="outside"):
        both.samples.actions(first + 8)
    config.cache = [str(cache.folder)]
    with pytest.raises(ValueError, match="one feature cache per data root"):
        SFTTask(config, policy=policy)


def test_streaming_retention_policies_build_the_cache(data, tmp_path):
    task = SFTTask(_config(data))
    gfm = task.policy.gfm
    trajectories = Trajectories(data)
    trajectories.entries = trajectories.entries[:1]
    size = task.policy.processor.config.gfm_image_size
    full = build_feature_cache(gfm, trajectories, tmp_path / "full", FeatureCacheConfig(image_size=size, dtype="float32"),
                               progress=False)
    streamed = build_feature_cache(gfm, trajectories, tmp_path / "sr", FeatureCacheConfig(
        image_size=size, dtype="float32", retention="start_recent", retention_kwargs={"start_frames": 1, "recent_frames": 1},
        store_confidences=True), progress=False)
    tid = trajectories.entries[0].id
    a, b = full.features(tid), streamed.features(tid)
    assert torch.allclose(a[23][:3], b[23][:3], atol=1e-5)  # identical while the window holds every frame
    assert not torch.allclose(a[23][4], b[23][4], atol=1e-4)  # frame 4 attends to a trimmed memory


def test_per_action_accuracy_counts_each_class(data):
    task = SFTTask(_config(data))
    indices = list(range(8))
    _, metrics = task.micro_loss(task.policy, indices, indices)
    targets = [task.samples.actions(i)[0] for i in indices]
    assert metrics["accuracy#count"] == 8
    for a, name in enumerate(("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")):
        assert metrics[f"acc_{name}#count"] == targets.count(a)
        assert 0 <= metrics[f"acc_{name}"] <= targets.count(a)
    assert sum(metrics[f"acc_{n}"] for n in ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")) == metrics["accuracy"]


def test_missing_cache_entries_and_unknown_presets_are_clear_errors(data, tmp_path):
    task = SFTTask(_config(data))
    trajectories = Trajectories(data)
    trajectories.entries = trajectories.entries[:1]
    size = task.policy.processor.config.gfm_image_size
    build_feature_cache(task.policy.gfm, trajectories, tmp_path / "c", FeatureCacheConfig(image_size=size), progress=False)
    config = _config(data)
    config.cache = str(tmp_path / "c")
    with pytest.raises(ValueError, match="lacks 2 trajectories"):
        SFTTask(config, policy=task.policy)
    with pytest.raises(KeyError, match="Did you mean 'small'"):
        sft_preset("smal")
    assert sft_preset("full").optim == OptimConfig(lr=2e-5, warmup_steps=500, weight_decay=0.0)


def test_recipe_json_round_trips_strictly(data, tmp_path):
    import json

    from adageovln.config import load_config
    from adageovln.training.sft import SFTConfig

    config = _config(data)
    train_policy(config, tmp_path / "run", stop_after=1, log=lambda m: None)
    assert load_config(SFTConfig, tmp_path / "run" / "recipe.json") == config
    raw = json.loads((tmp_path / "run" / "recipe.json").read_text())
    raw["loop"]["max_step"] = 3
    (tmp_path / "bad.json").write_text(json.dumps(raw))
    with pytest.raises(KeyError, match="max_steps"):
        load_config(SFTConfig, tmp_path / "bad.json")


def test_text_layers_build_an_all_attention_policy_and_refuse_an_init_with_its_own(data, tmp_path):
    from adageovln.errors import ConfigError

    config = _config(data)
    config.text_layers = "full_attention"
    task, _ = train_policy(config, tmp_path / "fa", log=lambda m: None)
    assert task.policy.vlm.config.text_config.layer_types == ["full_attention"] * 4
    config = _config(data)
    config.init = str(tmp_path / "fa" / "final")
    config.text_layers = "full_attention"
    with pytest.raises(ConfigError, match="brings its own layers"):
        SFTTask(config)
    config.text_layers = "hybrid"  # an init keeps its own pattern
    assert SFTTask(config).policy.vlm.config.text_config.layer_types == ["full_attention"] * 4
    config.processor = {**config.processor, "turn_style": "compact"}
    with pytest.raises(ConfigError, match="keeps its own turns"):
        SFTTask(config)


def test_repeat_oversamples_by_first_action_before_the_class_weights(data):
    from adageovln.training.sft import repeated_index

    assert repeated_index([[1], [0], [2], [0]], {"STOP": 3}) == [0, 1, 1, 1, 2, 3, 3, 3]
    # a window repeats as often as its most repeated turn
    assert repeated_index([[1, 1, 0], [2, 1]], {"STOP": 3, "TURN_LEFT": 2}) == [0, 0, 0, 1, 1]
    with pytest.raises(KeyError, match="unknown actions"):
        repeated_index([[1]], {"STOPP": 2})
    with pytest.raises(ValueError, match=">= 1"):
        repeated_index([[1]], {"STOP": 0})
    plain = SFTTask(_config(data))
    config = _config(data)
    config.repeat, config.class_balance = {"STOP": 4}, 1.0
    task = SFTTask(config, policy=plain.policy)
    stops = [i for i in range(len(plain.samples)) if plain.samples.actions(i)[0] == 0]
    assert len(stops) == 3 and task.num_samples() == len(plain.samples) + 3 * 3
    assert [task.index[i] for i in range(task.num_samples())].count(stops[0]) == 4
    firsts = torch.tensor([task.samples.actions(i)[0] for i in task.index])
    per_class = torch.stack([task.action_weights[a] * (firsts == a).sum() for a in firsts.unique()])
    torch.testing.assert_close(per_class, per_class.mean().expand_as(per_class))  # balanced after repetition
    repeated = task.index.index(stops[0])
    assert task.units([repeated], [0]) == task.units([repeated + 1], [0])  # a repeat is the same sample


def test_data_weights_enter_a_root_as_often_as_passing_it_that_many_times(data, tmp_path):
    from adageovln.errors import ConfigError

    write_synthetic(tmp_path / "other", num_trajectories=2, frames=6, size=64, seed=3)
    twice = _config(data)
    twice.data = [str(data), str(data), str(tmp_path / "other")]
    weighted = _config(data)
    weighted.data, weighted.data_weights = [str(data), str(tmp_path / "other")], [2, 1]
    a = SFTTask(twice)
    b = SFTTask(weighted, policy=a.policy)
    assert len(b.samples.parts) == 2 and b.num_samples() == a.num_samples()  # loaded once, weighed twice
    key = lambda task, i: (task.samples.actions(i), task.samples.turns(i))
    assert sorted(map(str, (key(a, i) for i in a.index))) == sorted(map(str, (key(b, i) for i in b.index)))
    torch.testing.assert_close(a.action_weights, b.action_weights)
    first_root = len(b.samples.parts[0])
    assert all(b.index.count(i) == 2 for i in range(first_root)) and b.index.count(first_root) == 1
    for bad in ([2], [2, 0], [2, 1.5]):
        weighted.data_weights = bad
        with pytest.raises(ConfigError, match="one integer >= 1 per data root"):
            SFTTask(weighted, policy=a.policy)


def test_action_weights_balance_the_classes_and_average_one():
    from adageovln.training.sft import action_weights

    first = [1] * 6 + [2] * 2 + [0] * 1 + [3] * 1
    plain = action_weights(first, 0.0)
    assert torch.allclose(plain, torch.ones(4))
    full = action_weights(first, 1.0)
    counts = torch.tensor([1.0, 6.0, 2.0, 1.0])
    assert torch.allclose(full * counts, torch.full((4,), 2.5))  # each class carries the same total weight
    assert float((full * counts).sum()) == pytest.approx(len(first))  # mean weight over the samples is 1
    assert torch.equal(action_weights([1, 1, 2], 1.0)[[0, 3]], torch.zeros(2))  # absent classes
    with pytest.raises(ValueError, match="class_balance"):
        action_weights(first, -0.5)


def test_class_balanced_loss_is_the_weighted_mean_of_the_rows(data):
    config = _config(data)
    config.class_balance = 1.0
    task = SFTTask(config)
    policy = task.policy.eval()
    indices = [0, 3, 4, 9]
    assert {task.samples.actions(i)[0] for i in indices} != {task.samples.actions(indices[0])[0]}
    weights = [float(task.action_weights[task.samples.actions(i)[0]]) for i in indices]
    tokens = [len(policy.processor.encode_actions(task.samples.actions(i))) for i in indices]
    with torch.no_grad():
        total, _ = task.micro_loss(policy, indices, indices)
        rows = [float(task.micro_loss(policy, [i], [p])[0]) / w for i, p, w in zip(indices, indices, weights)]
    assert task.units(indices, indices) == pytest.approx(sum(w * n for w, n in zip(weights, tokens)))
    assert float(total) == pytest.approx(sum(w * r for w, r in zip(weights, rows)), rel=1e-4)


def test_held_out_validator_scores_teacher_forced_predictions(data):
    from adageovln.training.sft import held_out_validator

    task = SFTTask(_config(data))
    policy = task.policy.train()
    result = held_out_validator(data, max_samples=6, batch=4)(policy)
    assert policy.training  # restored
    # the same samples through the training path give the same hits
    chosen = [round(i * (len(task.samples) - 1) / 5) for i in range(6)]
    policy.eval()
    with torch.no_grad():
        _, hits = task.micro_loss(policy, chosen, chosen)
    assert result["val_accuracy"] == pytest.approx(hits["accuracy"] / 6)
    present = [n for n in ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT") if hits[f"acc_{n}#count"]]
    assert result["val_balanced_accuracy"] == pytest.approx(
        sum(hits[f"acc_{n}"] / hits[f"acc_{n}#count"] for n in present) / len(present))
    assert math.isfinite(result["val_loss"]) and result["val_loss"] > 0
    assert all(0 <= result[f"val_auc_{n}"] <= 1 for n in present if f"val_auc_{n}" in result)
    assert 0 <= result["val_false_stop_rate"] <= 1


def test_false_stop_rate_counts_stop_answers_to_moving_labels_only():
    from adageovln.training.sft import false_stop_rate

    target = torch.tensor([0, 0, 1, 1, 2, 3])  # STOP, STOP, FWD, FWD, LEFT, RIGHT
    predicted = torch.tensor([0, 1, 0, 1, 0, 3])
    assert false_stop_rate(predicted, target) == pytest.approx(2 / 4)  # a STOP answered to FWD and to LEFT
    assert false_stop_rate(torch.tensor([1, 2]), torch.tensor([0, 0])) == 0.0  # no moving labels


def test_one_vs_rest_auc_ranks_each_actions_probability():
    from adageovln.training.sft import one_vs_rest_auc

    target = torch.tensor([0, 1, 1, 2, 2, 3])
    perfect = torch.nn.functional.one_hot(target, 4).float() * 5
    assert one_vs_rest_auc(perfect, target) == {n: 1.0 for n in ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")}
    assert all(v == 0.0 for v in one_vs_rest_auc(-perfect, target).values())
    # STOP's probability ranks its one sample above 3 of the 5 others: AUC 3/5
    scores = torch.zeros(6, 4)
    scores[:, 0] = torch.tensor([0.5, 0.0, 1.0, 0.2, 0.9, 0.1])
    assert one_vs_rest_auc(scores, target)["STOP"] == pytest.approx(3 / 5)
    assert "STOP" not in one_vs_rest_auc(scores[1:], target[1:])  # absent action: no AUC


def test_held_out_answer_spread_compares_prompts_of_different_trajectories(data):
    from adageovln.training.sft import held_out_answer_spread

    task = SFTTask(_config(data))
    spread = held_out_answer_spread(task.policy, data, samples=6)
    assert len(spread) == len(task.policy.vlm.model.language_model.layers)
    assert min(spread[:3]) > 1e-2  # a from-scratch policy's answer state reads its frames and instruction


def test_repeat_rates_compare_the_policys_repeats_with_the_labels():
    from adageovln.training.sft import repeat_rates

    previous = torch.tensor([-1, 1, 1, 2, -1, 3])
    predicted = torch.tensor([0, 1, 1, 2, 1, 3])  # repeats on all 4 turns with a previous one
    target = torch.tensor([0, 1, 2, 3, 1, 0])  # repeats on 1 of them
    # a copier: right on the one turn whose label repeats, wrong on the three where it changes
    assert repeat_rates(predicted, target, previous) == {"val_repeat_rate": 1.0, "val_label_repeat_rate": 0.25,
                                                          "val_change_accuracy": 0.0, "val_repeat_accuracy": 1.0}
    changes = repeat_rates(torch.tensor([0, 1, 2, 3, 1, 0]), target, previous)  # the labels themselves
    assert changes["val_change_accuracy"] == 1.0 and changes["val_repeat_rate"] == 0.25
    assert repeat_rates(predicted, target, torch.full((6,), -1)) == {}  # per-step samples: no previous turn


def test_evenly_spaced_indices_take_every_sample_when_asked_for_more():
    from adageovln.training.sft import evenly_spaced_indices

    assert evenly_spaced_indices(6, 64) == [0, 1, 2, 3, 4, 5]  # was [0]: the spacing used 64, not 6
    assert evenly_spaced_indices(11, 3) == [0, 5, 10]
    assert evenly_spaced_indices(5, 1) == [0]
