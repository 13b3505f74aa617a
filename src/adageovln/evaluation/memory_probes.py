"""Memory probes of a running evaluation, labelled by what they measure.

- GPU (`torch.cuda`): `cuda_allocated` = `torch.cuda.memory_allocated()` after each step (its mean
  is the paper's "mean allocated GPU memory") and `cuda_peak_allocated` =
  `torch.cuda.max_memory_allocated()` since the episode started.
- CPU: `cpu_rss` = the process's resident set size (psutil), which includes the Python
  interpreter, libraries and the renderer, and `cpu_live_tensors` = the bytes of the distinct
  storages of every live torch tensor found by the garbage collector (parameters, GFM-KV memory,
  feature buffers, caches), counted every `sample_every` steps because the scan costs milliseconds.
All values are bytes; reports convert with MB = 10^6 bytes.
"""

from __future__ import annotations

import gc
import warnings

import torch


def live_tensor_bytes() -> int:
    """Bytes of the distinct storages behind every live `torch.Tensor` (CPU and GPU)."""
    seen: dict[tuple[str, int], int] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # isinstance on deprecated torch objects warns
        objects = gc.get_objects()
        tensors = [o for o in objects if isinstance(o, torch.Tensor)]
    for obj in tensors:
        try:
            if obj.is_meta:
                continue
            storage = obj.untyped_storage()
            key = (str(obj.device), storage.data_ptr())
            seen[key] = max(seen.get(key, 0), storage.nbytes())
        except (RuntimeError, ReferenceError, NotImplementedError):
            continue  # tensors without storage (sparse, functional wrappers)
    return sum(seen.values())


def rss_bytes() -> int:
    import psutil

    return int(psutil.Process().memory_info().rss)


class MemoryProbe:
    """Per-step memory samples of one episode. `sample(step)` after each agent step."""

    def __init__(self, device: torch.device, sample_every: int = 10) -> None:
        self.device = device
        self.sample_every = sample_every
        self.cuda = device.type == "cuda"

    def start_episode(self) -> None:
        self.samples: dict[str, list[int]] = {}
        if self.cuda:
            torch.cuda.reset_peak_memory_stats(self.device)
            self.samples = {"cuda_allocated": [], "cuda_peak_allocated": []}
        else:
            self.samples = {"cpu_rss": [], "cpu_live_tensors": []}

    def sample(self, step: int, last: bool = False) -> None:
        if self.cuda:
            self.samples["cuda_allocated"].append(int(torch.cuda.memory_allocated(self.device)))
            self.samples["cuda_peak_allocated"].append(int(torch.cuda.max_memory_allocated(self.device)))
            return
        self.samples["cpu_rss"].append(rss_bytes())
        if step % self.sample_every == 0 or last:
            self.samples["cpu_live_tensors"].append(live_tensor_bytes())

    def summary(self) -> dict[str, dict[str, float]]:
        """{probe: {"mean": bytes, "peak": bytes, "samples": n}} over the episode's samples."""
        out = {}
        for name, values in self.samples.items():
            if values:
                out[name] = {"mean": sum(values) / len(values), "peak": float(max(values)), "samples": len(values)}
        return out


def device_description(device: torch.device) -> dict:
    """What ran the evaluation: the device name (GPU model or CPU), the torch threads and, on a
    CPU, its capability and bf16 flags (`adageovln.compute`)."""
    import platform

    if device.type == "cuda":
        return {"type": "cuda", "name": torch.cuda.get_device_name(device), "index": device.index or 0}
    from adageovln.compute import machine_report

    compute = machine_report(rates=False)
    return {"type": "cpu", "name": _cpu_name() or platform.machine(), "torch_threads": torch.get_num_threads(),
            "cpu_capability": compute["cpu_capability"], "cpu_bf16_flags": compute["cpu_bf16_flags"]}


def _cpu_name() -> str | None:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        return None
    return None
