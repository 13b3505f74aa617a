"""The navigation signals against their formulas, their degenerate inputs, and the group mapping."""

import math

import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from adageovln.memory.signals import (
    NoveltyTracker,
    confidence,
    descriptor,
    patch_to_group,
    pool_to_groups,
    relevance,
    top_entries,
    zscore,
)


def test_relevance_matches_the_formula_with_centering():
    u = torch.randn(6, 5)
    e = F.normalize(torch.randn(3, 5), dim=1)
    r = relevance(u, e)
    uc, ec = u - u.mean(0), e - e.mean(0)
    for p in range(6):
        best = max(float(F.cosine_similarity(uc[p], ec[j], dim=0)) for j in range(3))
        assert math.isclose(float(r[p]), (1 + best) / 2, abs_tol=1e-6)


def test_single_segment_is_not_centred():
    u = torch.randn(4, 3)
    e = F.normalize(torch.randn(1, 3), dim=1)
    expected = (1 + F.cosine_similarity(u - u.mean(0), e, dim=1)) / 2
    assert torch.allclose(relevance(u, e), expected, atol=1e-6)


def test_no_instruction_and_zero_vectors_give_neutral_relevance():
    u = torch.randn(4, 3)
    assert torch.equal(relevance(u, None), torch.full((4,), 0.5))
    assert torch.equal(relevance(u, torch.zeros(0, 3)), torch.full((4,), 0.5))
    same = torch.ones(4, 3)  # centred tokens are all zero
    assert torch.equal(relevance(same, F.normalize(torch.randn(2, 3), dim=1)), torch.full((4,), 0.5))


def test_odd_grid_maps_uncovered_patches_to_the_nearest_group():
    groups = patch_to_group(5, 3).reshape(5, 3)  # groups grid 2x1
    assert groups.tolist() == [[0, 0, 0], [0, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 1]]
    g = patch_to_group(37, 28)
    assert g.max() == 18 * 14 - 1 and g.shape == (37 * 28,)


def test_confidence_pools_groups_and_takes_the_minimum():
    grid_h, grid_w = 4, 2  # 2×2-pixel patches: the maps are 8×4
    depth_conf = torch.full((8, 4), 2.0)  # 1 - 1/2 = 0.5
    point_conf = torch.full((8, 4), 4.0)  # 1 - 1/4 = 0.75
    point_conf[:4] = 1.25  # top group: 1 - 1/1.25 = 0.2
    c = confidence(depth_conf, point_conf, grid_h, grid_w)
    assert torch.allclose(c, torch.tensor([0.2, 0.5]))
    assert pool_to_groups(torch.arange(16.0).reshape(4, 4), 2, 2).tolist() == [7.5]


def test_nan_confidence_is_untrusted_not_nan():
    depth_conf = torch.full((4, 4), 3.0)
    depth_conf[0, 0] = float("nan")
    c = confidence(depth_conf, torch.full((4, 4), 3.0), 2, 2)
    assert c.tolist() == [0.0]


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 12), st.integers(0, 2**31 - 1))
def test_incremental_novelty_equals_brute_force(frames, seed):
    gen = torch.Generator().manual_seed(seed)
    tracker = NoveltyTracker()
    ds = []
    for _ in range(frames):
        d = descriptor(torch.randn(6, 4, generator=gen))
        ds.append(d)
        tracker.add(d)
        nu = tracker.novelty()
        if len(ds) == 1:
            assert nu.tolist() == [0.0]
            continue
        sims = torch.stack(ds) @ torch.stack(ds).T
        sims.fill_diagonal_(-float("inf"))
        assert torch.allclose(nu, (1 - sims.max(dim=1).values) / 2, atol=1e-6)


def test_zscore_degenerate_inputs_are_zero():
    assert zscore(torch.tensor([3.0])).tolist() == [0.0]
    assert zscore(torch.full((5,), 0.7)).tolist() == [0.0] * 5
    assert zscore(torch.tensor([])).numel() == 0
    z = zscore(torch.tensor([1.0, 2.0, 3.0]))
    assert torch.allclose(z, torch.tensor([-1.2247449, 0.0, 1.2247449]))


def test_top_entries_breaks_ties_toward_preferred_then_newer():
    score = torch.tensor([1.0, 1.0, 1.0, 0.0])
    ids = torch.tensor([10, 30, 20, 40])
    assert top_entries(score, ids, 2).tolist() == [False, True, True, False]
    prefer = torch.tensor([True, False, False, False])
    assert top_entries(score, ids, 2, prefer).tolist() == [True, True, False, False]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([-float("inf"), -1.5, -0.0, 0.0, 0.25, 3.0, float("inf")]), min_size=1, max_size=30),
       st.integers(0, 31), st.randoms(use_true_random=False))
def test_top_entries_equals_a_lexicographic_sort(scores, count, rnd):
    n = len(scores)
    ids = torch.tensor(rnd.sample(range(1000), n))
    prefer = torch.tensor([rnd.random() < 0.3 for _ in range(n)])
    order = sorted(range(n), key=lambda i: (-(scores[i] + 0.0), not bool(prefer[i]), -int(ids[i])))
    expected = torch.zeros(n, dtype=torch.bool)
    expected[order[:count]] = True
    assert torch.equal(top_entries(torch.tensor(scores), ids, count, prefer), expected)
