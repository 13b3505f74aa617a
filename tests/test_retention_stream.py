"""Every retention policy streaming random frames through GeometryStream with the `tiny` VGGT."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from retention_support import GroupedEncoder

from adageovln.geometry import VGGT, GeometryStream
from adageovln.memory import RETENTION_POLICIES, KVShape, build_retention
from adageovln.memory.sizing import predict_steps

FRAMES, H, W = 7, 56, 84  # 4x6 patch grid, 24 patches + 5 special = 29 tokens per frame


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    model = VGGT.from_preset("tiny").eval()
    with torch.no_grad():
        model.aggregator.camera_token.normal_()
        model.aggregator.register_token.normal_()
    return model


@pytest.fixture(scope="module")
def frames():
    return torch.rand(FRAMES, 3, H, W, generator=torch.Generator().manual_seed(3))


def make_policy(name, tiny, **kwargs):
    p = 29
    budgets = [2 * p + 3 * g for g in range(tiny.config.depth)]  # about 2 frames per layer
    torch.manual_seed(1)
    encoder = GroupedEncoder(4, 6, tiny.config.feature_dim, 16)
    if name == "start_recent":
        kwargs = {"start_frames": 1, "recent_frames": 2, **kwargs}
    return build_retention(name, budgets=budgets, relevance_encoder=encoder, **kwargs), budgets


@pytest.mark.parametrize("name", sorted(RETENTION_POLICIES))
@torch.no_grad()
def test_policy_streams_through_the_geometry_model(name, tiny, frames):
    policy, budgets = make_policy(name, tiny)
    stream = GeometryStream(tiny, retention=policy, depths=(11,), heads=())
    policy.reset(F.normalize(torch.randn(3, 16), dim=1))  # the agent, after the stream's reset
    steps = stream.run(frames)
    memory = stream.memory
    p = memory.layout.tokens_per_frame
    assert p == 29
    for step, record in zip(steps, policy.meter.steps):
        assert record.candidate_bytes == step.candidate_bytes
        assert record.retained_bytes == step.memory_bytes
    if name == "full":
        assert memory.layer_tokens() == [FRAMES * p] * tiny.config.depth
    elif name == "start_recent":
        assert all(memory.frames_held(g).tolist() == [0, FRAMES - 2, FRAMES - 1] for g in range(len(memory)))
    elif name.startswith("start_recent"):
        assert memory.layer_tokens() == [FRAMES * p] * tiny.config.depth  # 7 frames < 8 + R
    elif name == "infinite":
        assert sum(memory.layer_tokens()) <= sum(budgets)
        assert all(set(range(p)) <= set(layer.ids[h].tolist()) for layer in memory.layers for h in range(layer.num_heads))
    else:
        assert memory.layer_tokens() == list(budgets)
    shape = KVShape(tiny.config.depth, tiny.config.num_heads, tiny.config.head_dim, 4)
    predicted = predict_steps(policy, memory.layout, tiny.config.depth, FRAMES)
    if name != "infinite":
        assert [s.retained_bytes(shape) for s in predicted] == [s.memory_bytes for s in steps]
    # the retained memory is what the next frame attends to: one more step runs on it
    nxt = stream.step(frames[0])
    assert nxt.frame_index == FRAMES and torch.isfinite(nxt.features[11]).all()


@torch.no_grad()
def test_instruction_survives_the_streams_reset_and_changes_the_selection(tiny, frames):
    kept = []
    for seed in (0, 1):
        policy, _ = make_policy("navigation", tiny, weights=(1.0, 0.0, 0.0))
        segments = F.normalize(torch.randn(2, 16, generator=torch.Generator().manual_seed(seed)), dim=1)
        policy.reset(segments)  # before the stream's own reset
        stream = GeometryStream(tiny, retention=policy, depths=(11,), heads=())
        stream.reset()
        assert policy.segment_embeddings is segments
        stream.run(frames[:4])
        kept.append(set(stream.memory.layers[0].ids[0].tolist()))
    assert kept[0] != kept[1]
