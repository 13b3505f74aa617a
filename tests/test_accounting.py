"""Memory accounting: the predicted bytes equal what the running memory holds, step by step."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from retention_support import GroupedEncoder, make_memory, run_stream

from adageovln.memory import MB, KVShape, TokenLayout, build_retention, predict_layer_tokens
from adageovln.memory.sizing import memory_table, predict_steps

EXACT = ["full", "start_recent", "start_recent_8+24", "navigation", "navigation_wo_transition", "ghost"]


@settings(max_examples=20, deadline=None)
@given(
    st.sampled_from(EXACT),
    st.integers(2, 4), st.integers(2, 4),
    st.integers(1, 3),
    st.integers(1, 14),
    st.sampled_from([torch.float32, torch.bfloat16]),
    st.integers(0, 1000),
)
def test_predicted_bytes_equal_the_running_memory(name, grid_h, grid_w, num_layers, frames, dtype, seed):
    layout = TokenLayout(2, grid_h, grid_w)
    p = layout.tokens_per_frame
    torch.manual_seed(seed)
    budgets = [p * (2 + g) + g for g in range(num_layers)]
    kwargs = {"start_frames": 2, "recent_frames": 3} if name == "start_recent" else {}
    policy = build_retention(name, budgets=budgets, relevance_encoder=GroupedEncoder(grid_h, grid_w, 8, 5), **kwargs)
    policy.reset()
    memory = make_memory(layout, num_layers, num_heads=2, head_dim=4, dtype=dtype)
    run_stream(policy, memory, frames, torch.Generator().manual_seed(seed))
    shape = KVShape(num_layers, 2, 4, torch.empty(0, dtype=dtype).element_size())
    predicted = predict_steps(policy, layout, num_layers, frames)
    for step, record in zip(predicted, policy.meter.steps):
        assert step.exact
        assert record.retained_layer_bytes == [t * shape.token_bytes for t in step.retained_layer_tokens]
        assert record.candidate_layer_bytes == [t * shape.token_bytes for t in step.candidate_layer_tokens]
    assert memory.nbytes == predicted[-1].retained_bytes(shape)


def test_infinite_prediction_is_exact_before_pruning_and_an_upper_bound_after():
    layout = TokenLayout(1, 2, 2)  # 5 tokens per frame
    policy = build_retention("infinite", budgets=[25, 25])
    memory = make_memory(layout, 2, 2, 4)
    run_stream(policy, memory, 12, torch.Generator().manual_seed(0))
    shape = KVShape(2, 2, 4, 4)
    for step, record in zip(predict_steps(policy, layout, 2, 12), policy.meter.steps):
        if step.exact:
            assert record.retained_bytes == step.retained_bytes(shape)
        else:
            assert record.retained_bytes <= step.retained_bytes(shape)
    assert not predict_steps(policy, layout, 2, 12)[-1].exact


def test_meter_reports_mean_and_peak_in_mb():
    layout = TokenLayout(1, 2, 2)
    policy = build_retention("start_recent", start_frames=1, recent_frames=1)
    memory = make_memory(layout, 1, 1, 4)
    run_stream(policy, memory, 4, torch.Generator().manual_seed(0))
    token = 2 * 1 * 4 * 4
    retained = [5 * token, 10 * token, 10 * token, 10 * token]
    summary = policy.meter.summary()
    assert summary["retained_mean_mb"] == pytest.approx(sum(retained) / 4 / MB)
    assert summary["retained_peak_mb"] == pytest.approx(10 * token / MB)
    assert summary["candidate_peak_mb"] == pytest.approx(15 * token / MB)
    policy.reset()
    assert policy.meter.summary()["steps"] == 0


def test_vggt_1b_sizes_match_the_architecture_arithmetic():
    shape = KVShape(24, 16, 64, 2)  # VGGT-1B, bf16
    assert shape.token_bytes == 4096
    layout = TokenLayout(5, 28, 37)  # 518x392: 1041 tokens per frame
    rows = {r.strategy: r for r in memory_table(["full", "start_recent_8+48", "navigation"], layout, shape, steps=100)}
    assert rows["full"].final_mb == pytest.approx(100 * 1041 * 24 * 4096 / MB)
    assert rows["start_recent_8+48"].final_mb == pytest.approx(56 * 1041 * 24 * 4096 / MB)
    nav_tokens = sum(predict_steps(build_retention("navigation", relevance_encoder=abs), layout, 24, 100)[-1].retained_layer_tokens)
    assert 900_000 - 24 < nav_tokens <= 900_000
    assert rows["navigation"].final_mb == pytest.approx(nav_tokens * 4096 / MB)
    assert rows["navigation"].total_budget == 900_000


def test_prediction_errors():
    with pytest.raises(KeyError, match="strategy"):
        predict_layer_tokens("lru", 0, 10, 2, (10, 10))
    with pytest.raises(ValueError, match="anchor"):
        predict_layer_tokens("ghost", 0, 10, 2, (5, 10))
    with pytest.raises(ValueError, match="step"):
        predict_layer_tokens("full", -1, 10, 2)
