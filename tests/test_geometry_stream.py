"""GeometryStream: streaming with the full cache equals the frame-causal batch forward; the KV
memory's bookkeeping; the retention hook; input errors."""

from __future__ import annotations

import pytest
import torch

from adageovln.geometry import VGGT, GeometryStream
from adageovln.memory import FrameEvidence, KVMemory, RetentionPolicy


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    model = VGGT.from_preset("tiny").eval()
    with torch.no_grad():  # make the special tokens distinguishable (the default init is ~1e-6)
        model.aggregator.camera_token.normal_()
        model.aggregator.register_token.normal_()
    return model


@pytest.fixture(scope="module")
def frames():
    return torch.rand(5, 3, 56, 84, generator=torch.Generator().manual_seed(7))


class RecordingPolicy(RetentionPolicy):
    """Keeps frames given by `keep(frame_index) -> bool` and records what it was shown."""

    name = "recording"
    needs = frozenset({"depth_conf", "point_conf", "pose_enc", "patch_embed_tokens"})
    needs_depths = frozenset({11})

    def __init__(self, keep=lambda f, t: True):
        self.keep_frame = keep
        self.seen: list[tuple[FrameEvidence, list[int]]] = []

    def select(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        self.seen.append((evidence, memory.layer_tokens()))
        for layer in memory.layers:
            frames = memory.layout.frame_of(layer.ids[0])
            keep = torch.tensor([self.keep_frame(int(f), evidence.frame_index) for f in frames])
            layer.keep(torch.nonzero(keep).flatten())


@torch.no_grad()
def test_full_cache_streaming_equals_frame_causal_batch(tiny, frames):
    batch = tiny(frames.unsqueeze(0), causal=True, depths=(11, 17, 23))
    stream = GeometryStream(tiny, depths=(11, 17, 23), heads=("camera", "depth", "point"))
    steps = stream.run(frames)
    start = tiny.aggregator.patch_start_idx
    for s, step in enumerate(steps):
        for d in (11, 17, 23):
            torch.testing.assert_close(step.features[d], batch["features"][d][0, s, start:], atol=2e-5, rtol=0)
        torch.testing.assert_close(step.depth_conf, batch["depth_conf"][0, s], atol=5e-5, rtol=0)
        torch.testing.assert_close(step.point_conf, batch["world_points_conf"][0, s], atol=5e-5, rtol=0)
        torch.testing.assert_close(step.depth, batch["depth"][0, s, ..., 0], atol=5e-5, rtol=0)
        torch.testing.assert_close(step.pose_enc, batch["pose_enc"][0, s], atol=2e-5, rtol=0)
    # and the bidirectional forward really differs (the mask matters)
    bidir = tiny(frames.unsqueeze(0), depths=(23,), heads=())
    assert (bidir["features"][23][0, 0] - batch["features"][23][0, 0]).abs().max() > 1e-3


@torch.no_grad()
def test_memory_holds_every_token_with_metadata_and_exact_bytes(tiny, frames):
    stream = GeometryStream(tiny, depths=(), heads=())
    steps = stream.run(frames[:3])
    cfg = tiny.config
    layout = stream.memory.layout
    assert (layout.num_special, layout.grid_h, layout.grid_w) == (5, 4, 6)
    p = layout.tokens_per_frame
    for layer in stream.memory.layers:
        assert layer.keys.shape == (cfg.num_heads, 3 * p, cfg.head_dim)
        ids = layer.ids[0]
        assert torch.equal(layout.frame_of(ids), torch.arange(3).repeat_interleave(p))
        assert torch.equal(layout.is_special(ids), torch.tensor(([True] * 5 + [False] * 24) * 3))
        assert torch.equal(layout.patch_index(ids)[5:p], torch.arange(24))
    per_frame = cfg.depth * p * 2 * cfg.embed_dim * 4  # layers × tokens × (K, V) × C × float32
    assert [s.memory_bytes for s in steps] == [per_frame, 2 * per_frame, 3 * per_frame]
    assert stream.memory.nbytes == sum(stream.memory.layer_bytes()) == 3 * per_frame
    # new_kv of the last frame is the tail of the memory
    k_last, _v_last = steps[-1].new_kv[4]
    torch.testing.assert_close(stream.memory.layers[4].keys[:, -p:], k_last, atol=0, rtol=0)


@torch.no_grad()
def test_retention_hook_sees_candidates_and_evidence(tiny, frames):
    policy = RecordingPolicy(keep=lambda f, t: f == 0 or f == t)  # anchor + current frame
    stream = GeometryStream(tiny, retention=policy, depths=(17,), heads=())
    assert set(stream.heads) == {"camera", "depth", "point"}  # added for the policy's needs
    steps = stream.run(frames)
    p = stream.memory.layout.tokens_per_frame
    candidate_tokens = [tokens[0] for _, tokens in policy.seen]
    assert candidate_tokens == [p, 2 * p, 3 * p, 3 * p, 3 * p]  # M_{t-1} ∪ KV_t
    assert [s.memory_bytes < s.candidate_bytes for s in steps] == [False, False, True, True, True]
    for t, (evidence, _) in enumerate(policy.seen):
        assert evidence.frame_index == t
        assert set(evidence.features) == {11}
        assert evidence.features[11].shape == (24, tiny.config.feature_dim)
        assert evidence.depth_conf.shape == (56, 84) and (evidence.depth_conf > 1).all()
        assert evidence.point_conf.shape == (56, 84) and evidence.pose_enc.shape == (9,)
        assert evidence.patch_embed_tokens.shape == (24, tiny.config.embed_dim)
    assert stream.memory.frames_held(0).tolist() == [0, 4]


@torch.no_grad()
def test_frame_index_not_cache_length_picks_the_special_token_slot(tiny, frames):
    """With everything but the current frame evicted, frame 3 still uses slot 1 (not slot 0)."""
    stream = GeometryStream(tiny, retention=RecordingPolicy(keep=lambda f, t: False), depths=(23,), heads=())
    steps = stream.run(frames[:4])
    assert stream.memory.layer_tokens() == [0] * tiny.config.depth
    alone = GeometryStream(tiny, depths=(23,), heads=())
    first = alone.step(frames[3])  # frame index 0: slot 0
    isolated = tiny.aggregator.stream_step(
        frames[3:4], 1, [_EmptyCache() for _ in range(tiny.config.depth)], keep_layers=(23,)
    )[0][23][0, 0, 5:]
    torch.testing.assert_close(steps[3].features[23], isolated, atol=1e-6, rtol=0)
    assert (steps[3].features[23] - first.features[23]).abs().max() > 1e-3


class _EmptyCache:
    def extend(self, k, v):
        return k, v


def test_only_requested_outputs_are_computed(tiny, frames):
    stream = GeometryStream(tiny, depths=(11,), heads=("depth",))
    step = stream.step(frames[0])
    assert set(step.features) == {11}
    assert step.depth is not None and step.point_conf is None and step.pose_enc is None
    assert tiny.layers_needed(("depth",), (11,)) == {4, 11, 17, 23}
    assert tiny.layers_needed((), (11,)) == {11}


def test_bad_frames_get_clear_errors(tiny, frames):
    stream = GeometryStream(tiny)
    with pytest.raises(ValueError, match=r"frame must be \[3, H, W\]"):
        stream.step(torch.rand(56, 84, 3))
    with pytest.raises(ValueError, match="not a multiple of the patch size 14"):
        stream.step(torch.rand(3, 50, 84))
    stream.step(frames[0])
    with pytest.raises(ValueError, match="call reset"):
        stream.step(torch.rand(3, 42, 42))
    stream.reset()
    assert stream.step(torch.rand(3, 42, 42)).frame_index == 0
    with pytest.raises(ValueError, match="camera_mode"):
        GeometryStream(tiny, camera_mode="bidirectional")
    with pytest.raises(ValueError, match="unknown head"):
        GeometryStream(tiny, heads=("track",))
    with pytest.raises(ValueError, match="out of range"):
        GeometryStream(tiny, depths=(24,))
