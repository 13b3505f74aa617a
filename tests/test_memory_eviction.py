"""LayerKV eviction: `retain` (order-free, moves only what it must) and `keep` (ordered), property-based."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from adageovln.memory import LayerKV


def filled_layer(n: int, heads: int = 3, head_dim: int = 2) -> LayerKV:
    layer = LayerKV(heads, head_dim, torch.float32)
    k = torch.arange(heads * n * head_dim, dtype=torch.float32).reshape(heads, n, head_dim)
    layer.append(k, -k, torch.arange(n))
    return layer


def entries(layer: LayerKV, head: int) -> dict[int, tuple]:
    return {int(i): (tuple(k.tolist()), tuple(v.tolist())) for i, k, v in zip(layer.ids[head], layer.keys[head], layer.values[head])}


@settings(max_examples=60, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=40))
def test_retain_shared_mask_keeps_exactly_the_masked_entries(bits):
    layer = filled_layer(len(bits))
    before = [entries(layer, h) for h in range(3)]
    mask = torch.tensor(bits)
    layer.retain(mask)
    kept_ids = {i for i, b in enumerate(bits) if b}
    for h in range(3):
        assert entries(layer, h) == {i: before[h][i] for i in kept_ids}
    assert layer.length == len(kept_ids)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 30), st.integers(0, 30), st.randoms(use_true_random=False))
def test_retain_per_head_keeps_each_heads_own_entries(n, keep, rnd):
    keep = min(keep, n)
    layer = filled_layer(n)
    before = [entries(layer, h) for h in range(3)]
    mask = torch.zeros(3, n, dtype=torch.bool)
    chosen = [sorted(rnd.sample(range(n), keep)) for _ in range(3)]
    for h, c in enumerate(chosen):
        mask[h, c] = True
    layer.retain(mask)
    for h in range(3):
        assert entries(layer, h) == {i: before[h][i] for i in chosen[h]}


def test_retain_moves_only_entries_beyond_the_new_length():
    layer = filled_layer(10)
    mask = torch.ones(10, dtype=torch.bool)
    mask[2] = False  # one hole: only the kept entry at position 9 fills it
    layer.retain(mask)
    assert layer.ids[0].tolist() == [0, 1, 9, 3, 4, 5, 6, 7, 8]


def test_retain_rejects_wrong_masks():
    layer = filled_layer(5)
    with pytest.raises(ValueError, match="bool"):
        layer.retain(torch.ones(5))
    with pytest.raises(ValueError, match="same number"):
        layer.retain(torch.tensor([[1, 1, 0, 0, 0], [1, 0, 0, 0, 0], [1, 1, 0, 0, 0]], dtype=torch.bool))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.booleans(), min_size=1, max_size=30))
def test_keep_ascending_index_matches_reference(bits):
    layer = filled_layer(len(bits))
    ref_k, ref_ids = layer.keys.clone(), layer.ids.clone()
    index = torch.tensor([i for i, b in enumerate(bits) if b], dtype=torch.int64)
    layer.keep(index)
    assert torch.equal(layer.keys, ref_k[:, index])
    assert torch.equal(layer.ids, ref_ids[:, index])


def test_keep_rejects_out_of_range():
    layer = filled_layer(4)
    with pytest.raises(IndexError):
        layer.keep(torch.tensor([0, 7]))


def test_reserve_preallocates_so_appends_do_not_reallocate():
    layer = LayerKV(2, 4, torch.float32)
    layer.reserve(30)
    buffer = layer._k
    for f in range(3):
        layer.append(torch.ones(2, 10, 4), torch.ones(2, 10, 4), torch.arange(10) + 10 * f)
    assert layer._k is buffer and layer.capacity == 30 and layer.length == 30
    layer.reserve(5)  # never shrinks
    assert layer.capacity == 30
