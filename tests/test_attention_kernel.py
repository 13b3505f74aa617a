"""The blocked (online-softmax) attention kernel against PyTorch's SDPA on random inputs."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from adageovln.geometry.aggregator import frame_causal_mask
from adageovln.geometry.attention import blocked_attention

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _qkv(nq, nk, dtype, heads=3, dim=16, seed=0, scale=3.0):
    gen = torch.Generator().manual_seed(seed)
    # scale > 1 gives peaked softmaxes, so the running maximum and the rescaling matter
    q, k, v = (scale * torch.randn(2, heads, n, dim, generator=gen) for n in (nq, nk, nk))
    return q.to(dtype), k.to(dtype), v.to(dtype)


def _masks(nq, nk):
    gen = torch.Generator().manual_seed(1)
    random = torch.rand(nq, nk, generator=gen) < 0.3
    random[:, 0] = True  # every query sees at least one key
    streaming = None  # the streaming step: frame t attends to every retained key and to itself
    causal = frame_causal_mask(3, nq // 3)  # the frame-causal batch forward (nq == nk)
    return {"streaming": streaming, "frame_causal": causal, "random": random}


@pytest.mark.parametrize("mask_name", ["streaming", "frame_causal", "random"])
@pytest.mark.parametrize("block", [1, 7, 64, 4096])
def test_blocked_attention_equals_sdpa_in_fp32(mask_name, block):
    q, k, v = _qkv(21, 21, torch.float32)
    mask = _masks(21, 21)[mask_name]
    expected = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    got = blocked_attention(q, k, v, mask, block=block)
    assert got.dtype == torch.float32 and got.shape == expected.shape
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)  # |values| ~ 3; reordering only


@pytest.mark.parametrize("mask_name", ["streaming", "frame_causal", "random"])
def test_blocked_attention_in_bf16_is_as_close_to_fp32_as_sdpa_in_bf16(mask_name):
    """bf16 rounds q, k, v, the probabilities before the PV matmul and the output; the kernel's
    error against the fp32 result stays within twice SDPA's own bf16 error (+ one bf16 ulp of 1)."""
    q, k, v = _qkv(30, 30, torch.float32, seed=3)
    mask = _masks(30, 30)[mask_name]
    q16, k16, v16 = q.bfloat16(), k.bfloat16(), v.bfloat16()
    exact = F.scaled_dot_product_attention(q16.float(), k16.float(), v16.float(), attn_mask=mask)
    sdpa = F.scaled_dot_product_attention(q16, k16, v16, attn_mask=mask)
    got = blocked_attention(q16, k16, v16, mask, block=8)
    assert got.dtype == torch.bfloat16
    sdpa_error = (sdpa.float() - exact).abs().max()
    assert (got.float() - exact).abs().max() <= 2 * sdpa_error + 2**-7


def test_blocked_attention_over_a_long_memory_with_a_short_query_block():
    """The streaming shape: few queries (one frame), many keys (the memory), keys not a block multiple."""
    q, k, v = _qkv(5, 1000, torch.float32, heads=2, seed=4)
    expected = F.scaled_dot_product_attention(q, k, v)
    torch.testing.assert_close(blocked_attention(q, k, v, block=128), expected, atol=1e-5, rtol=1e-5)


def test_a_query_that_sees_no_key_gets_zeros_and_bad_input_is_refused():
    q, k, v = _qkv(4, 6, torch.float32)
    mask = torch.ones(4, 6, dtype=torch.bool)
    mask[2] = False
    out = blocked_attention(q, k, v, mask, block=4)
    assert torch.equal(out[:, :, 2], torch.zeros_like(out[:, :, 2]))
    torch.testing.assert_close(out[:, :, [0, 1, 3]], F.scaled_dot_product_attention(q, k, v)[:, :, [0, 1, 3]])
    with pytest.raises(ValueError, match="bool"):
        blocked_attention(q, k, v, mask.float())
    with pytest.raises(ValueError, match=r"\[B, H, Nk, d\]"):
        blocked_attention(q, k[:, :, :, :3], v)
    with pytest.raises(ValueError, match="block"):
        blocked_attention(q, k, v, block=0)
