"""`adageovln info`: versions, compute devices and which optional parts are importable."""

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


def collect_info() -> dict:
    """Return a JSON-serialisable description of the installation and the machine."""
    import torch

    import adageovln
    from adageovln.geometry.config import PRESETS

    cuda = torch.cuda.is_available()
    return {
        "adageovln": adageovln.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda": {
            "available": cuda,
            "devices": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else [],
        },
        "cpu_capability": getattr(torch.backends.cpu, "get_cpu_capability", lambda: "unknown")(),
        "geometry_presets": sorted(PRESETS),
        "optional": {name: {"for": what, "version": package_version(name)} for name, what in OPTIONAL_PACKAGES.items()},
    }


def format_info(info: dict) -> str:
    lines = [
        f"adageovln {info['adageovln']}  python {info['python']}  torch {info['torch']}",
        f"platform: {info['platform']}",
        f"cpu: capability {info['cpu_capability']}, {info['torch_threads']} torch threads",
        "cuda: " + (", ".join(info["cuda"]["devices"]) if info["cuda"]["available"] else "not available"),
        "geometry presets: " + ", ".join(info["geometry_presets"]),
        "optional parts:",
    ]
    for name, entry in info["optional"].items():
        state = entry["version"] or "missing"
        lines.append(f"  {name:<13} {state:<12} {entry['for']}")
    return "\n".join(lines)
