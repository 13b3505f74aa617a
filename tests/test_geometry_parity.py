"""Parity with the upstream VGGT / StreamVGGT reference outputs (shared/fixtures/vggt).

Tolerances are the fixture README's suggestions for an independent float32 re-implementation;
this implementation reaches 0.0 max abs error on every aggregator layer, head output, K/V cache
and DINO tensor (pose of the causal camera mode: ≤ 5e-7 against the batch-causal reference).
"""

from __future__ import annotations

import pytest
import torch
from geometry_fixtures import fixture_images, fixture_outputs, load_tiny_model

from adageovln.geometry import GeometryStream

TOKENS_ATOL = 2e-5
DENSE_ATOL = 5e-5
POINTS_ATOL = 1e-3
HEAD_KEYS = {
    "pose_enc": TOKENS_ATOL,
    "depth": DENSE_ATOL,
    "depth_conf": DENSE_ATOL,
    "world_points": POINTS_ATOL,
    "world_points_conf": DENSE_ATOL,
}


@pytest.fixture(autouse=True)
def _deterministic():
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(previous)


def assert_close(actual: torch.Tensor, expected: torch.Tensor, atol: float, what: str) -> None:
    assert actual.shape == expected.shape, f"{what}: shape {tuple(actual.shape)} != {tuple(expected.shape)}"
    err = (actual.float() - expected.float()).abs().max().item()
    assert err <= atol, f"{what}: max abs error {err:.3g} > {atol:.3g}"


@torch.no_grad()
def test_batch_forward_matches_upstream_vggt():
    model = load_tiny_model()
    ref = fixture_outputs("tiny_conv")
    out = model(fixture_images(), depths=range(4))
    for i in range(4):
        assert_close(out["features"][i], ref[f"aggregator.layer.{i}"], TOKENS_ATOL, f"layer {i}")
    for key, atol in HEAD_KEYS.items():
        assert_close(out[key], ref[key], atol, key)
    assert_close(torch.stack(out["pose_enc_list"]), ref["pose_enc_list"], TOKENS_ATOL, "pose_enc_list")
    assert int(ref["aggregator.patch_start_idx"]) == model.aggregator.patch_start_idx


@torch.no_grad()
def test_patch_tokens_and_positions_match_upstream():
    from adageovln.geometry.rope import token_positions

    model = load_tiny_model()
    ref = fixture_outputs("tiny_conv")
    images = fixture_images()
    assert_close(model.aggregator.embed_patches(images[0]), ref["aggregator.patch_tokens"], TOKENS_ATOL, "patch tokens")
    pos = token_positions(3, 4, model.aggregator.patch_start_idx)
    assert torch.equal(pos.expand(3, -1, -1), ref["aggregator.pos"])


@torch.no_grad()
def test_frame_causal_batch_matches_upstream_streamvggt():
    model = load_tiny_model()
    ref = fixture_outputs("tiny_stream")
    out = model(fixture_images(), causal=True, depths=range(4))
    for i in range(4):
        assert_close(out["features"][i], ref[f"causal.aggregator.layer.{i}"], TOKENS_ATOL, f"causal layer {i}")
    for key, atol in HEAD_KEYS.items():
        assert_close(out[key], ref[f"causal.{key}"], atol, f"causal {key}")


@torch.no_grad()
@pytest.mark.parametrize("camera_mode", ["streamvggt", "causal"])
def test_streaming_matches_upstream_per_frame(camera_mode):
    model = load_tiny_model()
    ref = fixture_outputs("tiny_stream")
    stream = GeometryStream(model, depths=range(4), heads=("camera", "depth", "point"), camera_mode=camera_mode)
    steps = stream.run(fixture_images()[0])
    start = model.aggregator.patch_start_idx
    for s, step in enumerate(steps):
        assert step.frame_index == s
        for i in range(4):
            layer = ref[f"stream.frame.{s}.aggregator.layer.{i}"][0, 0]
            assert_close(step.features[i], layer[start:], TOKENS_ATOL, f"frame {s} layer {i}")
            frame_kv = step.new_kv[i]
            assert frame_kv[0].shape == (4, 17, 16)
        assert_close(step.depth, ref[f"stream.frame.{s}.depth"][0, 0, ..., 0], DENSE_ATOL, f"frame {s} depth")
        assert_close(step.depth_conf, ref[f"stream.frame.{s}.depth_conf"][0, 0], DENSE_ATOL, f"frame {s} depth_conf")
        assert_close(step.world_points, ref[f"stream.frame.{s}.world_points"][0, 0], POINTS_ATOL, f"frame {s} points")
        assert_close(step.point_conf, ref[f"stream.frame.{s}.world_points_conf"][0, 0], DENSE_ATOL, f"frame {s} point conf")
        if camera_mode == "streamvggt":  # upstream's streaming camera head, quirk included
            assert_close(step.pose_enc, ref[f"stream.frame.{s}.pose_enc"][0, 0], TOKENS_ATOL, f"frame {s} pose")
            assert_close(step.pose_enc_list, ref[f"stream.frame.{s}.pose_enc_list"][:, 0, 0], TOKENS_ATOL, "pose list")
        else:  # our default: equals the frame-causal batch camera head
            assert_close(step.pose_enc, ref["causal.pose_enc"][0, s], TOKENS_ATOL, f"frame {s} causal pose")
            assert (step.pose_enc - ref[f"stream.frame.{s}.pose_enc"][0, 0]).abs().max() > 1e-3


@torch.no_grad()
def test_streaming_kv_memory_matches_upstream_cache():
    model = load_tiny_model()
    ref = fixture_outputs("tiny_stream")
    stream = GeometryStream(model, depths=(), heads=("camera",), camera_mode="streamvggt")
    stream.run(fixture_images()[0])
    for i, layer in enumerate(stream.memory.layers):
        assert_close(layer.keys, ref[f"stream.kv.layer.{i}.k_normed_roped"][0], TOKENS_ATOL, f"K layer {i}")
        assert_close(layer.values, ref[f"stream.kv.layer.{i}.v"][0].flatten(1, 2), TOKENS_ATOL, f"V layer {i}")
    for j, cache in enumerate(stream._camera_caches[0]):
        assert_close(cache.k[0], ref[f"stream.camera_kv.block.{j}.k"][0, :, :, 0], TOKENS_ATOL, f"camera K block {j}")
        assert_close(cache.v[0], ref[f"stream.camera_kv.block.{j}.v"][0, :, :, 0], TOKENS_ATOL, f"camera V block {j}")


@torch.no_grad()
def test_dino_patch_embed_matches_upstream():
    model = load_tiny_model("dinov2")
    ref = fixture_outputs("dino_patch_embed")
    dino = model.aggregator.patch_embed
    images = fixture_images()[0]
    normalised = (images - model.aggregator._mean) / model.aggregator._std
    assert_close(dino.patch_embed(normalised), ref["dino.patch_conv_tokens"], TOKENS_ATOL, "patch conv")
    assert_close(dino.interpolate_pos_embed(3, 4), ref["dino.pos_embed_interp_3x4"], TOKENS_ATOL, "pos 3x4")
    assert_close(dino.interpolate_pos_embed(28, 37), ref["dino.pos_embed_interp_28x37"], TOKENS_ATOL, "pos 28x37")
    assert_close(dino.prepare_tokens(normalised), ref["dino.prepared_tokens"], TOKENS_ATOL, "prepared tokens")
    features = dino.forward_features(normalised)
    for key in ("x_norm_clstoken", "x_norm_regtokens", "x_norm_patchtokens", "x_prenorm"):
        assert_close(features[key], ref[f"dino.{key}"], TOKENS_ATOL, key)
    out = model(fixture_images(), heads=(), depths=[3])
    assert_close(out["features"][3], ref["aggregator.layer.3"], TOKENS_ATOL, "aggregator layer 3 with DINO")


def test_vggt_1b_preset_state_dict_equals_official_manifest():
    from conftest import require_fixture

    from adageovln.geometry import VGGT, VGGTConfig

    manifest = {}
    for line in require_fixture("vggt/vggt_1b_state_dict_keys.tsv").read_text().splitlines():
        key, shape = line.split("\t")
        manifest[key] = tuple(int(n) for n in shape.strip("()").split(",") if n.strip())
    assert len(manifest) == 1797
    expected = {k: v for k, v in manifest.items() if not k.startswith("track_head.")}
    with torch.device("meta"):
        model = VGGT(VGGTConfig.preset("vggt-1b"))
    ours = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert list(ours) == list(expected)  # same keys, same order
    assert ours == expected
    assert sum(v.numel() for v in model.state_dict().values()) == 1_190_596_120
