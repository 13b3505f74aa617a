"""KV store mechanics: in-place growth, shared and per-head keeps, token-id metadata, bytes."""

from __future__ import annotations

import pytest
import torch

from adageovln.memory import KVMemory, LayerKV, TokenLayout


def filled_layer(frames: int, layout: TokenLayout, heads: int = 2, dim: int = 4) -> LayerKV:
    layer = LayerKV(heads, dim, torch.float32)
    for f in range(frames):
        p = layout.tokens_per_frame
        k = torch.arange(f * p, (f + 1) * p, dtype=torch.float32).view(1, p, 1).expand(heads, p, dim)
        layer.append(k.clone(), -k.clone(), layout.frame_ids(f))
    return layer


def test_append_grows_in_place_and_keeps_order():
    layout = TokenLayout(num_special=2, grid_h=2, grid_w=3)
    layer = filled_layer(10, layout)
    assert layer.length == 80 and layer.capacity >= 80
    assert torch.equal(layer.keys[0, :, 0], torch.arange(80, dtype=torch.float32))
    assert torch.equal(layer.ids[1], torch.arange(80))
    assert layer.nbytes == 2 * 2 * 80 * 4 * 4


def test_shared_and_per_head_keep():
    layout = TokenLayout(num_special=1, grid_h=1, grid_w=3)
    layer = filled_layer(3, layout)  # 12 tokens
    layer.keep(torch.tensor([0, 4, 5, 11]))
    assert torch.equal(layer.ids[0], torch.tensor([0, 4, 5, 11]))
    assert torch.equal(layer.values[1, :, 0], -torch.tensor([0.0, 4, 5, 11]))
    layer.keep(torch.tensor([[0, 2], [1, 3]]))
    assert torch.equal(layer.ids, torch.tensor([[0, 5], [4, 11]]))
    assert torch.equal(layer.keys[:, :, 0], torch.tensor([[0.0, 5], [4, 11]]))
    assert layer.nbytes == 2 * 2 * 2 * 4 * 4
    layer.append(torch.zeros(2, 4, 4), torch.zeros(2, 4, 4), layout.frame_ids(7))
    assert layer.ids[0].tolist() == [0, 5, 28, 29, 30, 31]


def test_keep_rejects_bad_indices():
    layer = filled_layer(1, TokenLayout(1, 1, 2))
    with pytest.raises(IndexError):
        layer.keep(torch.tensor([0, 3]))
    with pytest.raises(ValueError, match="index must be"):
        layer.keep(torch.zeros(3, 1, dtype=torch.int64))
    with pytest.raises(ValueError, match="must both be"):
        layer.append(torch.zeros(2, 3, 4), torch.zeros(2, 3, 5), torch.arange(3))


def test_layout_metadata_from_ids():
    layout = TokenLayout(num_special=5, grid_h=2, grid_w=2)
    ids = layout.frame_ids(3)
    assert layout.frame_of(ids).tolist() == [3] * 9
    assert layout.is_special(ids).tolist() == [True] * 5 + [False] * 4
    assert layout.patch_index(ids).tolist() == [-1] * 5 + [0, 1, 2, 3]


def test_memory_accounting_sums_layers():
    layout = TokenLayout(1, 1, 1)
    memory = KVMemory(layout, num_layers=3, num_heads=2, head_dim=8, dtype=torch.bfloat16)
    for i, layer in enumerate(memory.layers):
        for f in range(i + 1):
            layer.append(torch.zeros(2, 2, 8), torch.zeros(2, 2, 8), layout.frame_ids(f))
    assert memory.layer_tokens() == [2, 4, 6]
    assert memory.layer_bytes() == [2 * 2 * 2 * 8 * 2 * n for n in (1, 2, 3)]
    assert memory.nbytes == sum(memory.layer_bytes())
