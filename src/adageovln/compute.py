"""Compute dtype by device capability, and the machine's measured matmul rates.

bf16 is a trap on some CPUs: without AMX or AVX512-BF16, PyTorch emulates bf16 matmuls and they
run several times *slower* than fp32; with AMX they run several times faster. `compute_dtype`
is the one place that decides, and every default that used to pick bf16 unconditionally asks it:

- CUDA: bf16 where the device supports it (`torch.cuda.is_bf16_supported()`), else fp32 (fp16
  needs loss scaling in training and is never picked silently).
- CPU: bf16 only when `/proc/cpuinfo` lists `amx_bf16` or `avx512_bf16` (on a machine without
  `/proc/cpuinfo`: when PyTorch's probe finds AMX tiles or AVX512-BF16), else fp32.

`machine_report()` is what `adageovln info` and every benchmark print next to their timings:
the CPU capability, the bf16 flags and the measured matmul GFLOP/s of each dtype.

torch is imported inside the functions, so that the command line can name `DTYPE_CHOICES` without it.
"""

from __future__ import annotations

import statistics
import time
from functools import cache
from pathlib import Path

from adageovln.errors import ConfigError

DTYPE_NAMES = {"fp32": "float32", "bf16": "bfloat16", "fp16": "float16"}  # short name -> torch dtype name
DTYPE_CHOICES = ("auto", "fp32", "bf16")  # what a `--dtype` flag accepts
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
_CPUINFO = Path("/proc/cpuinfo")


def torch_dtype(name: str):
    """The torch dtype of a short name ("fp32", "bf16", "fp16")."""
    import torch

    return getattr(torch, DTYPE_NAMES[name])


def torch_cpu_capability() -> str:
    """PyTorch's CPU kernel level: "AVX512", "AVX2", "DEFAULT", ... ("unknown" on old torch)."""
    import torch

    get = getattr(torch.backends.cpu, "get_cpu_capability", None)
    return get() if get is not None else "unknown"


@cache
def cpu_flags(cpuinfo: Path = _CPUINFO) -> frozenset[str]:
    """The CPU feature flags of `/proc/cpuinfo` (empty where the file does not exist)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def torch_bf16_support() -> bool:
    """What PyTorch's own CPU probe says (AMX tiles or AVX512-BF16); False where torch has no probe."""
    import torch

    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(probe() for probe in probes if probe is not None)


def cpu_has_fast_bf16(flags: frozenset[str] | None = None) -> bool:
    """True when bf16 matmuls run natively on this CPU (AMX or AVX512-BF16).

    `flags`: CPU flags (default: `cpu_flags()`, from `/proc/cpuinfo`); where none are known (no
    `/proc/cpuinfo`), PyTorch's own probe decides (`torch_bf16_support`)."""
    flags = cpu_flags() if flags is None else flags
    if flags:
        return any(f in flags for f in BF16_CPU_FLAGS)
    return torch_bf16_support()


def compute_dtype(device=None, requested: str = "auto"):
    """The dtype to compute in on `device` (default: CUDA if available, else CPU).

    `requested`: "auto" (by capability, see the module doc), "fp32" or "bf16" (or "fp16"); a
    torch dtype name ("bfloat16", "float32") is accepted too. Bad names are a `ConfigError`.
    """
    import torch

    aliases = {long: short for short, long in DTYPE_NAMES.items()}
    name = aliases.get(requested, requested)
    if name != "auto":
        if name not in DTYPE_NAMES:
            raise ConfigError(f"dtype {requested!r} is not one of {(*DTYPE_CHOICES, 'fp16')}; use auto to pick by capability")
        return torch_dtype(name)
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float32
    if device.type == "cpu":
        return torch.bfloat16 if cpu_has_fast_bf16() else torch.float32
    return torch.float32


def dtype_name(dtype) -> str:
    """"fp32" / "bf16" / "fp16" of a torch dtype."""
    for name in DTYPE_NAMES:
        if torch_dtype(name) == dtype:
            return name
    raise ValueError(f"no short name for {dtype}")


def matmul_gflops(dtype, n: int = 2048, reps: int = 3, device="cpu", max_seconds: float = 2.0) -> float:
    """Measured rate of an `n`³ matmul in `dtype` on `device` (median of `reps`), GFLOP/s; see
    `matmul_rate` for the size actually timed."""
    return matmul_rate(dtype, n, reps, device, max_seconds)[0]


def matmul_rate(dtype, n: int = 2048, reps: int = 3, device="cpu", max_seconds: float = 2.0) -> tuple[float, int]:
    """(GFLOP/s, size): the median rate of `reps` square matmuls in `dtype` on `device`, at size `n`
    or, where `reps` + 1 of them would take longer than `max_seconds` (bf16 without native support
    runs at ≈ 1 GFLOP/s on an AVX2 CPU: two minutes at n = 2048), at the largest multiple of 128
    that fits, as a 128³ probe estimates (≥ 128)."""
    import torch

    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)

    def timed(size: int) -> tuple[torch.Tensor, torch.Tensor, float]:
        a = torch.randn(size, size, device=device).to(dtype)
        b = torch.randn(size, size, device=device).to(dtype)
        sync()
        start = time.perf_counter()
        a @ b
        sync()
        return a, b, time.perf_counter() - start

    probe = min(n, 128)
    _, _, seconds = timed(probe)
    _, _, seconds = timed(probe)  # the first call also pays one-time setup
    fits = probe * (max_seconds / ((reps + 1) * max(seconds, 1e-9))) ** (1 / 3)
    size = max(probe, min(n, int(fits) // 128 * 128))
    a, b, _ = timed(size)  # warm-up at the timed size
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        a @ b
        sync()
        times.append(time.perf_counter() - start)
    return 2 * size**3 / statistics.median(times) / 1e9, size


def machine_report(rates: bool = True, n: int = 2048, device="cpu") -> dict:
    """CPU capability, bf16 flags, the auto dtype and (with `rates`) the fp32 / bf16 matmul GFLOP/s
    on `device` at `torch.get_num_threads()` threads, with the size each was timed at
    (`matmul_rate`: at most `n`, less where a dtype is slow). JSON-serialisable."""
    import torch

    flags = cpu_flags()
    report = {
        "cpu_capability": torch_cpu_capability(),
        "cpu_bf16_flags": [f for f in BF16_CPU_FLAGS if f in flags],
        "torch_bf16_probe": torch_bf16_support(),
        "auto_dtype": dtype_name(compute_dtype(device)),
        "threads": torch.get_num_threads(),
    }
    if rates:
        measured = {name: matmul_rate(torch_dtype(name), n, device=device) for name in ("fp32", "bf16")}
        report["matmul_n"] = {name: size for name, (_, size) in measured.items()}
        report["matmul_gflops"] = {name: round(rate, 1) for name, (rate, _) in measured.items()}
    return report


def format_machine(report: dict) -> str:
    """One line of `machine_report()`: capability, bf16 flags, auto dtype, threads, matmul rates."""
    flags = ", ".join(report["cpu_bf16_flags"]) or "no amx_bf16/avx512_bf16"
    line = f"capability {report['cpu_capability']} ({flags}), auto dtype {report['auto_dtype']}, {report['threads']} threads"
    if "matmul_gflops" in report:
        rates = ", ".join(f"{k} {v:.1f} at {report['matmul_n'][k]}³" for k, v in report["matmul_gflops"].items())
        line += f"; matmul GFLOP/s: {rates}"
    return line
