"""Loading and saving VGGT checkpoints: formats, dtype, head selection and clear errors."""

from __future__ import annotations

import json
import warnings

import pytest
import torch
from safetensors.torch import save_file

from adageovln.geometry import VGGT, VGGTConfig
from adageovln.geometry.checkpoint import CheckpointError, load_vggt, read_config


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return VGGT.from_preset("tiny").eval()


@pytest.fixture(scope="module")
def images():
    return torch.rand(1, 2, 3, 56, 70, generator=torch.Generator().manual_seed(3))


def outputs_equal(a: VGGT, b: VGGT, images: torch.Tensor) -> bool:
    with torch.no_grad():
        out_a, out_b = a(images), b(images)
    return all(torch.equal(out_a[k], out_b[k]) for k in ("pose_enc", "depth", "depth_conf", "world_points"))


def test_save_pretrained_round_trips(tiny, images, tmp_path):
    tiny.save_pretrained(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "model.safetensors"]
    loaded = VGGT.from_pretrained(tmp_path)
    assert loaded.config == tiny.config
    assert outputs_equal(tiny, loaded, images)


def test_official_model_pt_with_track_head_keys_loads_and_warns_once(tiny, images, tmp_path):
    state = dict(tiny.state_dict())
    state["track_head.tracker.query_ref_token"] = torch.zeros(1, 2, 388)
    state["track_head.feature_extractor.norm.weight"] = torch.ones(64)
    torch.save(state, tmp_path / "model.pt")
    tiny.config.save(tmp_path / "config.json")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = VGGT.from_pretrained(tmp_path)
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and "skipped 2 track_head" in messages[0]
    assert outputs_equal(tiny, loaded, images)


def test_single_file_and_bf16_load(tiny, tmp_path):
    save_file({k: v.contiguous() for k, v in tiny.state_dict().items()}, str(tmp_path / "weights.safetensors"))
    tiny.config.save(tmp_path / "config.json")
    loaded = load_vggt(tmp_path / "weights.safetensors", dtype=torch.bfloat16)
    assert {p.dtype for p in loaded.parameters()} == {torch.bfloat16}
    assert not any(p.is_meta for p in loaded.parameters())
    assert loaded.aggregator._mean.dtype == torch.float32  # normalisation stays float32
    with torch.no_grad():
        out = loaded(torch.rand(1, 1, 3, 56, 56))
    assert torch.isfinite(out["depth"].float()).all() and (out["depth_conf"] > 1).all()


def test_head_selection_skips_keys_and_computes_only_those(tiny, tmp_path):
    tiny.save_pretrained(tmp_path)
    loaded = load_vggt(tmp_path, heads=("depth",))
    assert loaded.camera_head is None and loaded.point_head is None
    with torch.no_grad():
        out = loaded(torch.rand(1, 1, 3, 56, 56))
    assert set(out) == {"depth", "depth_conf"}
    with pytest.raises(ValueError, match="without its camera head"):
        loaded(torch.rand(1, 1, 3, 56, 56), heads=("camera",))


def test_mismatched_checkpoint_lists_every_problem(tiny, tmp_path):
    state = dict(tiny.state_dict())
    del state["aggregator.camera_token"]
    state["aggregator.extra_thing"] = torch.zeros(3)
    state["depth_head.norm.weight"] = torch.zeros(5)
    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp_path / "model.safetensors"))
    tiny.config.save(tmp_path / "config.json")
    with pytest.raises(CheckpointError) as err:
        VGGT.from_pretrained(tmp_path)
    text = str(err.value)
    assert "missing (1): aggregator.camera_token" in text
    assert "unexpected (1): aggregator.extra_thing" in text
    assert "mis-shaped (1): depth_head.norm.weight: checkpoint (5,)" in text


def test_wrong_architecture_is_reported(tiny, tmp_path):
    tiny.save_pretrained(tmp_path)
    VGGTConfig.preset("small").save(tmp_path / "config.json")
    with pytest.raises(CheckpointError, match="does not match the VGGT architecture"):
        VGGT.from_pretrained(tmp_path)


@pytest.mark.parametrize("suffix", [".safetensors", ".pt"])
def test_corrupt_file_gives_clear_error(tiny, tmp_path, suffix):
    tiny.save_pretrained(tmp_path)
    good = (tmp_path / "model.safetensors").read_bytes()
    bad = tmp_path / "bad" / f"model{suffix}"
    bad.parent.mkdir()
    bad.write_bytes(good[: len(good) // 3])
    tiny.config.save(bad.parent / "config.json")
    with pytest.raises(CheckpointError, match="cannot read the checkpoint"):
        VGGT.from_pretrained(bad.parent)


def test_missing_path_and_unknown_suffix(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        VGGT.from_pretrained(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match="holds no model.safetensors"):
        VGGT.from_pretrained(tmp_path)
    (tmp_path / "weights.bin").write_bytes(b"x")
    with pytest.raises(CheckpointError, match="unknown checkpoint type"):
        VGGT.from_pretrained(tmp_path / "weights.bin")


def test_upstream_hub_config_means_official_architecture(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"img_size": 518, "patch_size": 14, "embed_dim": 1024}))
    assert read_config(tmp_path / "config.json") == VGGTConfig.preset("vggt-1b")
    (tmp_path / "config.json").write_text(json.dumps({"img_size": 518, "patch_size": 14, "embed_dim": 512}))
    with pytest.raises(CheckpointError, match="only the official"):
        read_config(tmp_path / "config.json")


def test_config_loading_is_strict(tmp_path):
    data = VGGTConfig.preset("tiny").to_dict()
    assert VGGTConfig.from_dict(data) == VGGTConfig.preset("tiny")
    data["embed_dimm"] = data.pop("embed_dim")
    with pytest.raises(KeyError, match="did you mean 'embed_dim'"):
        VGGTConfig.from_dict(data)
    with pytest.raises(KeyError, match="Did you mean 'small'"):
        VGGTConfig.preset("smal")
