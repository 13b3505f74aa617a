"""Retention policies on random synthetic streams (property-based), plus their defined edge cases."""

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from retention_support import GroupedEncoder, append_frame, make_evidence, make_memory, run_stream

from adageovln.memory import (
    RETENTION_POLICIES,
    NavigationRetention,
    TokenLayout,
    build_retention,
)

BUDGETED = ["navigation", "navigation_wo_instruction", "navigation_wo_confidence", "navigation_wo_transition", "ghost"]
U_DIM = 6


@st.composite
def streams(draw):
    layout = TokenLayout(draw(st.integers(1, 3)), draw(st.integers(2, 5)), draw(st.integers(2, 5)))
    num_layers = draw(st.integers(1, 3))
    p = layout.tokens_per_frame
    budgets = [draw(st.integers(p, 5 * p)) for _ in range(num_layers)]
    return {
        "layout": layout,
        "num_layers": num_layers,
        "num_heads": draw(st.integers(1, 2)),
        "budgets": budgets,
        "frames": draw(st.integers(1, 12)),
        "segments": draw(st.integers(0, 3)),
        "seed": draw(st.integers(0, 2**31 - 1)),
    }


def build(name, s, **kwargs):
    layout = s["layout"]
    torch.manual_seed(s["seed"])
    encoder = GroupedEncoder(layout.grid_h, layout.grid_w, 8, U_DIM)
    policy = build_retention(name, budgets=s["budgets"], relevance_encoder=encoder, **kwargs)
    gen = torch.Generator().manual_seed(s["seed"])
    segments = F.normalize(torch.randn(s["segments"], U_DIM, generator=gen), dim=1) if s["segments"] else None
    policy.reset(segments)
    memory = make_memory(layout, s["num_layers"], s["num_heads"])
    return policy, memory, gen


def id_sets(memory):
    return [[set(layer.ids[h].tolist()) for h in range(layer.num_heads)] for layer in memory.layers]


@settings(max_examples=25, deadline=None)
@given(streams(), st.sampled_from(BUDGETED))
def test_budgeted_policies_fill_but_never_exceed_each_layer_budget(s, name):
    policy, memory, gen = build(name, s)
    candidates = {}

    def check(phase, t, mem, evidence):
        if phase == "before":
            candidates[t] = mem.layer_tokens()
            return
        for g, layer in enumerate(mem.layers):
            assert layer.length == min(candidates[t][g], s["budgets"][g])
            assert len(set(layer.ids[0].tolist())) == layer.length
            for h in range(layer.num_heads):
                assert torch.equal(layer.ids[h], layer.ids[0])  # head-shared selection

    run_stream(policy, memory, s["frames"], gen, check)


@settings(max_examples=25, deadline=None)
@given(streams())
def test_infinite_stays_within_its_dynamic_budgets_and_keeps_frame_zero(s):
    total = 2 * sum(s["budgets"])
    s = {**s, "budgets": [total // s["num_layers"]] * s["num_layers"]}
    policy, memory, gen = build("infinite", s)
    p = s["layout"].tokens_per_frame
    step_budgets = {}

    def check(phase, t, mem, evidence):
        if phase == "before":
            step_budgets[t] = policy.layer_budgets(len(mem), sum(s["budgets"]))
            return
        for g, layer in enumerate(mem.layers):
            assert layer.length <= step_budgets[t][g]
            for h in range(layer.num_heads):
                assert set(range(p)) <= set(layer.ids[h].tolist())  # frame-0 anchor, every head

    run_stream(policy, memory, s["frames"], gen, check)


@settings(max_examples=20, deadline=None)
@given(streams())
def test_full_keeps_everything(s):
    policy, memory, gen = build("full", s)
    run_stream(policy, memory, s["frames"], gen)
    everything = set(range(s["frames"] * s["layout"].tokens_per_frame))
    assert all(heads == [everything] * s["num_heads"] for heads in id_sets(memory))


@settings(max_examples=25, deadline=None)
@given(streams(), st.integers(0, 4), st.integers(1, 5))
def test_start_recent_keeps_exactly_the_first_and_most_recent_frames(s, start, recent):
    policy, memory, gen = build("start_recent", s, start_frames=start, recent_frames=recent)
    layout = s["layout"]

    def check(phase, t, mem, evidence):
        if phase == "before":
            return
        frames = {f for f in range(t + 1) if f < start or f > t - recent}
        expected = {f * layout.tokens_per_frame + k for f in frames for k in range(layout.tokens_per_frame)}
        assert all(heads == [expected] * s["num_heads"] for heads in id_sets(mem))

    run_stream(policy, memory, s["frames"], gen, check)


@settings(max_examples=25, deadline=None)
@given(streams())
def test_ghost_never_evicts_frame_zero(s):
    policy, memory, gen = build("ghost", s)
    p = s["layout"].tokens_per_frame

    def check(phase, t, mem, evidence):
        if phase == "after":
            for layer in mem.layers:
                assert set(range(p)) <= set(layer.ids[0].tolist())

    run_stream(policy, memory, s["frames"], gen, check)


@settings(max_examples=25, deadline=None)
@given(streams(), st.sampled_from(["relevance", "confidence", "novelty"]))
def test_single_active_signal_ranks_by_that_signal(s, signal):
    weights = {"relevance": (1.0, 0.0, 0.0), "confidence": (0.0, 1.0, 0.0), "novelty": (0.0, 0.0, 1.0)}[signal]
    policy, memory, gen = build("navigation", s, weights=weights)
    layout = s["layout"]
    before = {}

    def signal_of(ids):
        frame, patch = layout.frame_of(ids), layout.patch_index(ids)
        if signal == "relevance":
            return policy.relevance_table[frame, patch]
        if signal == "confidence":
            return policy.confidence_table[frame, patch]
        return policy.novelty_per_frame(torch.device("cpu"))[frame]

    def check(phase, t, mem, evidence):
        if phase == "before":
            before[t] = [layer.ids[0].clone() for layer in mem.layers]
            return
        for g, layer in enumerate(mem.layers):
            kept = set(layer.ids[0].tolist())
            cand = before[t][g]
            patches = cand[~layout.is_special(cand)]
            kept_mask = torch.tensor([int(i) in kept for i in patches])
            if kept_mask.all() or not kept_mask.any():
                continue
            values = signal_of(patches)
            assert values[kept_mask].min() >= values[~kept_mask].max() - 1e-6

    run_stream(policy, memory, s["frames"], gen, check)


@settings(max_examples=20, deadline=None)
@given(streams())
def test_navigation_scores_are_finite(s):
    policy, memory, gen = build("navigation", s)
    layout = s["layout"]

    def check(phase, t, mem, evidence):
        if phase == "before":
            return
        novelty = policy.novelty_per_frame(torch.device("cpu"))
        for layer in mem.layers:
            ids = layer.ids[0]
            score = policy.scores(layout, ids, novelty)
            special = layout.is_special(ids)
            assert torch.isfinite(score[~special]).all()
            assert not torch.isnan(score).any()
            frames_with_patches = set(layout.frame_of(ids[~special]).tolist())
            for i in torch.nonzero(special).squeeze(1).tolist():
                assert torch.isfinite(score[i]) == (int(layout.frame_of(ids[i])) in frames_with_patches)

    run_stream(policy, memory, s["frames"], gen, check)


def small_stream():
    return {"layout": TokenLayout(2, 4, 3), "num_layers": 2, "num_heads": 2, "budgets": [30, 44],
            "frames": 8, "segments": 2, "seed": 3}


def test_degenerate_signals_keep_the_budget_and_stay_finite():
    s = small_stream()
    policy, memory, gen = build("navigation", {**s, "segments": 0})  # no instruction
    layout = s["layout"]
    for t in range(s["frames"]):
        append_frame(memory, gen)
        evidence = make_evidence(layout, t, gen)
        evidence.depth_conf = torch.full_like(evidence.depth_conf, 3.0)  # zero variance
        evidence.point_conf[0, 0] = float("nan")  # a NaN group
        policy.select(memory, evidence)
        assert memory.layer_tokens() == [min((t + 1) * layout.tokens_per_frame, b) for b in s["budgets"]]
    assert torch.equal(policy.relevance_table, torch.full_like(policy.relevance_table, 0.5))
    assert float(policy.confidence_table[:, 0].max()) == 0.0  # the NaN group is untrusted
    novelty = policy.novelty_per_frame(torch.device("cpu"))
    for layer in memory.layers:
        assert not torch.isnan(policy.scores(layout, layer.ids[0], novelty)).any()


def test_empty_instruction_equals_no_instruction():
    s = small_stream()
    results = []
    for segments in (None, torch.zeros(0, U_DIM)):
        policy, memory, gen = build("navigation", {**s, "segments": 0})
        policy.reset(segments)
        run_stream(policy, memory, s["frames"], gen)
        results.append(id_sets(memory))
    assert results[0] == results[1]


def test_reset_makes_a_second_episode_identical_to_the_first():
    s = small_stream()
    policy, memory, _gen = build("navigation", s)
    segments = F.normalize(torch.randn(2, U_DIM, generator=torch.Generator().manual_seed(1)), dim=1)
    outcomes = []
    for _ in range(2):
        policy.reset(segments)
        memory = make_memory(s["layout"], s["num_layers"], s["num_heads"])
        run_stream(policy, memory, s["frames"], torch.Generator().manual_seed(7))
        outcomes.append(id_sets(memory))
    assert outcomes[0] == outcomes[1]


def test_frames_out_of_order_ask_for_reset():
    s = small_stream()
    policy, memory, gen = build("navigation", s)
    run_stream(policy, memory, 2, gen)
    with pytest.raises(ValueError, match="reset"):
        policy.select(memory, make_evidence(s["layout"], 0, gen))


def test_construction_errors_are_clear():
    with pytest.raises(ValueError, match="relevance_encoder"):
        NavigationRetention(budgets=[10])
    with pytest.raises(ValueError, match="weights"):
        NavigationRetention(budgets=[10], weights=(0.0, 0.0, 0.0))
    assert NavigationRetention(budgets=[10], weights=(0.0, 1.0, 0.0)).needs_depths == frozenset()
    with pytest.raises(KeyError, match="navigation"):
        build_retention("navigator")
    with pytest.raises(TypeError, match="start_frame"):
        build_retention("start_recent", start_frame=3)
    assert build_retention("full", budgets="900K", relevance_encoder=None).name == "full"


def test_ghost_budget_below_the_anchor_is_an_error():
    s = {**small_stream(), "budgets": [10, 10]}
    policy, memory, gen = build("ghost", s)
    with pytest.raises(ValueError, match="anchor"):
        run_stream(policy, memory, 3, gen)


def test_every_registered_policy_runs_a_stream():
    s = small_stream()
    for name in RETENTION_POLICIES:
        policy, memory, gen = build(name, {**s, "budgets": [60, 70]})
        run_stream(policy, memory, s["frames"], gen)
        assert len(policy.meter.steps) == s["frames"]


def test_infinite_prunes_per_head_and_rebalances_layers():
    s = {**small_stream(), "budgets": [40, 40], "frames": 10}
    policy, memory, gen = build("infinite", s)
    run_stream(policy, memory, s["frames"], gen)
    assert sum(memory.layer_tokens()) <= 80 and max(memory.layer_tokens()) < 10 * 14
    assert bool((policy.last_scores != 0).all())  # both layers pruned and scored
    layer = memory.layers[0]
    assert set(layer.ids[0].tolist()) != set(layer.ids[1].tolist())  # heads keep different tokens
    budgets = policy.layer_budgets(2, 80)
    assert budgets != [40, 40] and sum(budgets) <= 80


def test_infinite_key_scores_are_cosines_to_the_mean_normalised_key():
    from adageovln.memory.infinite import InfiniteRetention

    keys = torch.randn(2, 9, 4)
    anchor = torch.zeros(2, 9, dtype=torch.bool)
    anchor[:, :3] = True
    unit = F.normalize(keys, dim=-1)
    mean = unit[:, 3:].mean(dim=1)
    expected = torch.einsum("hnd,hd->hn", unit, mean)
    assert torch.allclose(InfiniteRetention.key_scores(keys, anchor), expected, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_infinite_with_incremental_key_norms_selects_exactly_as_renormalising_every_step(dtype):
    """The memory keeps ‖k‖ per entry (computed once, moved with it); the selections equal those of
    re-normalising every key at every step, token for token, over a stream that prunes every step."""
    from adageovln.memory.infinite import InfiniteRetention

    class Renormalising(InfiniteRetention):  # the policy as it was: every key's norm recomputed each step
        @staticmethod
        def key_scores(keys, anchor, norms=None):
            return InfiniteRetention.key_scores(keys, anchor)

    layout = TokenLayout(2, 3, 4)
    memories, policies = [], [InfiniteRetention(budgets=[60, 45, 45]), Renormalising(budgets=[60, 45, 45])]
    for _ in policies:
        memories.append(make_memory(layout, num_layers=3, num_heads=2, head_dim=8, dtype=dtype))
    gens = [torch.Generator().manual_seed(7) for _ in policies]
    for t in range(25):
        for policy, memory, gen in zip(policies, memories, gens):
            append_frame(memory, gen)
            policy.select(memory, make_evidence(layout, t, gen))
        for a, b in zip(memories[0].layers, memories[1].layers, strict=True):
            assert torch.equal(a.ids, b.ids), f"step {t}: selections differ"
            assert torch.equal(a.key_norms(), b.keys.float().norm(dim=-1))
    assert torch.equal(policies[0].last_scores, policies[1].last_scores)
    assert all(memory.frames_held(0).numel() < 25 for memory in memories)  # it did prune


def test_layer_key_norms_follow_appends_keeps_and_retains():
    layout = TokenLayout(1, 2, 2)
    memory = make_memory(layout, num_layers=1, num_heads=2, head_dim=4)
    gen = torch.Generator().manual_seed(0)
    layer = memory.layers[0]
    append_frame(memory, gen)
    assert torch.equal(layer.key_norms(), layer.keys.norm(dim=-1))  # first call: computed for what is held
    for step in range(6):
        append_frame(memory, gen)  # grows the buffer (capacity doubles) with norms kept
        mask = torch.rand(2, layer.length, generator=gen).argsort(dim=1) < layer.length - 3
        layer.retain(mask) if step % 2 else layer.keep(torch.arange(layer.length - 2, -1, -1))
        assert torch.equal(layer.key_norms(), layer.keys.norm(dim=-1))
