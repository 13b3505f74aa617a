"""`adageovln info`: versions, compute devices, the CPU's bf16 capability with the measured matmul
rate of each dtype (`adageovln.compute`), and which optional parts are importable."""

from __future__ import annotations

import importlib
import importlib.metadata
import platform

OPTIONAL_PACKAGES = {
    "transformers": "policy (Qwen3.5 VLM)",
    "tokenizers": "policy (compact vocabularies)",
    "moderngl": "world (headless renderer)",
    "fastdtw": "world / metrics (VLN-CE nDTW)",
    "scipy": "world (geodesic distance fields)",
    "websockets": "serve (policy server)",
    "msgpack": "serve (policy server)",
    "habitat": "habitat backend (optional extra)",
    "flash-linear-attention": "gpu (fast Qwen3.5 Gated-DeltaNet kernels)",
    "causal-conv1d": "gpu (fast Qwen3.5 short convolutions)",
}


def package_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        try:
            module = importlib.import_module(name)
        except ImportError:
            return None
        return getattr(module, "__version__", "unknown")


def collect_info(rates: bool = True) -> dict:
    """Return a JSON-serialisable description of the installation and the machine; `rates`
    measures the fp32 / bf16 matmul GFLOP/s (about a second)."""
    import torch

    import adageovln
    from adageovln.compute import machine_report
    from adageovln.geometry.config import PRESETS

    cuda = torch.cuda.is_available()
    return {
        "adageovln": adageovln.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "cuda": {
            "available": cuda,
            "devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else [],
        },
        "machine": machine_report(rates=rates),
        "geometry_presets": sorted(PRESETS),
        "optional": {name: {"for": what, "version": package_version(name)} for name, what in OPTIONAL_PACKAGES.items()},
    }


def format_info(info: dict) -> str:
    from adageovln.compute import format_machine

    lines = [
        f"adageovln {info['adageovln']}  python {info['python']}  torch {info['torch']}",
        f"platform: {info['platform']}",
        "cpu: " + format_machine(info["machine"]),
        "cuda: " + (", ".join(info["cuda"]["devices"]) if info["cuda"]["available"] else "not available"),
        "geometry presets: " + ", ".join(info["geometry_presets"]),
        "optional parts:",
    ]
    for name, entry in info["optional"].items():
        state = entry["version"] or "missing"
        lines.append(f"  {name:<22} {state:<12} {entry['for']}")
    return "\n".join(lines)
