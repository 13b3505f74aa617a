"""Shared pieces of the evaluation tests: tiny random checkpoints, eval configs, a CLI runner.

The `tiny_world` and `tiny_checkpoint` fixtures that go with them live in `conftest.py`.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
MAX_STEPS = 8


def save_tiny_checkpoint(folder: Path, mapping: str = "hierarchical", seed: int = 0) -> Path:
    from adageovln.policy import AdaGeoVLNPolicy

    torch.manual_seed(seed)
    AdaGeoVLNPolicy.from_preset("tiny", mapping=mapping, fusion={"scale_init": 1.0}).save_pretrained(folder)
    return folder


def eval_config(checkpoint: Path, world: Path, out: Path, **overrides):
    from adageovln.evaluation.config import EvalConfig

    fields = {"checkpoint": str(checkpoint), "data_dir": str(world), "num_episodes": None, "max_steps": MAX_STEPS,
              "retention": "navigation", "budget": 21 * 24 * 4, "output_dir": str(out), "threads": 1, "progress": False,
              "view_episodes": 1}
    fields.update(overrides)
    return EvalConfig(**fields)


def cli_env() -> dict[str, str]:
    """Environment for a child `python -m adageovln.cli`: this checkout's src first."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT / "src"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["OMP_NUM_THREADS"] = "1"
    return env


def config_flags(checkpoint: Path, world: Path, out: Path) -> list[str]:
    """The CLI flags that give `eval_config(checkpoint, world, out)`."""
    return ["--checkpoint", str(checkpoint), "--data-dir", str(world), "--num-episodes", "all",
            "--max-steps", str(MAX_STEPS), "--retention", "navigation", "--budget", str(21 * 24 * 4),
            "--out", str(out), "--threads", "1", "--workers", "1", "--view-episodes", "1", "--no-progress"]


def python_cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "adageovln.cli", *args]


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(python_cli(*args), env=cli_env(), capture_output=True, text=True, timeout=timeout, check=False)
