"""Compute dtype by capability (`adageovln.compute`) and the dtype flags that use it."""

from __future__ import annotations

import pytest
import torch

from adageovln import compute
from adageovln.errors import ConfigError


@pytest.mark.parametrize(
    ("flags", "fast"),
    [
        ({"fpu", "avx512f", "amx_bf16", "amx_tile"}, True),
        ({"fpu", "avx512f", "avx512_bf16"}, True),
        ({"fpu", "avx2", "avx512f", "avx512bw"}, False),  # AVX512 without BF16: bf16 is emulated, slow
    ],
)
def test_cpu_bf16_by_flags(flags, fast):
    assert compute.cpu_has_fast_bf16(frozenset(flags)) is fast


def test_cpu_flags_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: x\nflags\t\t: fpu sse avx512f amx_bf16\n\nprocessor\t: 1\n")
    assert compute.cpu_flags(info) == frozenset({"fpu", "sse", "avx512f", "amx_bf16"})
    assert compute.cpu_flags(tmp_path / "absent") == frozenset()


def test_no_cpuinfo_falls_back_to_torch_probe(monkeypatch):
    monkeypatch.setattr(compute, "torch_bf16_support", lambda: True)
    assert compute.cpu_has_fast_bf16(frozenset())
    monkeypatch.setattr(compute, "torch_bf16_support", lambda: False)
    assert not compute.cpu_has_fast_bf16(frozenset())


@pytest.mark.parametrize("fast", [True, False])
def test_auto_dtype_on_cpu_follows_capability(monkeypatch, fast):
    monkeypatch.setattr(compute, "cpu_has_fast_bf16", lambda: fast)
    assert compute.compute_dtype("cpu") == (torch.bfloat16 if fast else torch.float32)
    # an explicit request is honoured whatever the capability
    assert compute.compute_dtype("cpu", "fp32") == torch.float32
    assert compute.compute_dtype("cpu", "bf16") == torch.bfloat16
    assert compute.compute_dtype("cpu", "bfloat16") == torch.bfloat16


def test_auto_dtype_on_cuda_asks_the_device(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    assert compute.compute_dtype("cuda") == torch.float32
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: True)
    assert compute.compute_dtype("cuda") == torch.bfloat16


def test_bad_dtype_name_is_one_clear_error():
    with pytest.raises(ConfigError, match=r"dtype 'bf61'.*auto"):
        compute.compute_dtype("cpu", "bf16".replace("16", "61"))


def test_machine_report_has_capability_and_rates():
    torch.set_num_threads(1)
    report = compute.machine_report(n=128)
    assert report["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert report["auto_dtype"] == compute.dtype_name(compute.compute_dtype("cpu"))
    assert set(report["matmul_gflops"]) == {"fp32", "bf16"} and all(v > 0 for v in report["matmul_gflops"].values())
    assert report["matmul_n"] == {"fp32": 128, "bf16": 128}  # at most n
    line = compute.format_machine(report)
    assert report["cpu_capability"] in line and "fp32" in line and "bf16" in line


def test_training_dtype_flag(monkeypatch):
    from adageovln.training.loop import LoopConfig

    assert LoopConfig().dtype == "fp32"
    with pytest.raises(ValueError, match="LoopConfig.dtype"):
        LoopConfig(dtype="float64")
    from adageovln.training.sft import sft_preset

    assert sft_preset("full").loop.dtype == "auto"


def test_train_command_dtype_flags():
    from adageovln.cli import build_parser

    parser = build_parser()
    base = ["train", "--data", "d", "--out", "o"]
    assert parser.parse_args(base).dtype is None  # the preset's loop.dtype
    assert parser.parse_args([*base, "--dtype", "auto"]).dtype == "auto"
    assert parser.parse_args([*base, "--bf16"]).dtype == "bf16"  # deprecated alias
    with pytest.raises(SystemExit):
        parser.parse_args([*base, "--dtype", "fp64"])


def test_matmul_rate_shrinks_the_size_to_its_time_cap():
    torch.set_num_threads(1)
    rate, size = compute.matmul_rate(torch.float32, n=1024, max_seconds=1e-6)  # nothing fits: the 128³ floor
    assert size == 128 and rate > 0
    rate, size = compute.matmul_rate(torch.float32, n=256, max_seconds=60.0)  # all of n fits
    assert size == 256 and rate > 0
