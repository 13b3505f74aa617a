"""Shared test configuration: where the upstream parity fixtures live.

The fixtures are read in place from `../shared/fixtures` beside the repository (override with the
environment variable ADAGEOVLN_FIXTURES). Where they are absent the parity tests skip with a reason,
except under CI (`CI=true`), where a missing fixture is a failure so the parity tests can never
silently stop running.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO_ROOT = Path(__file__).resolve().parents[1]


def fixtures_root() -> Path:
    override = os.environ.get("ADAGEOVLN_FIXTURES")
    return Path(override) if override else REPO_ROOT.parent / "shared" / "fixtures"


def require_fixture(relative: str) -> Path:
    """Path of a fixture file or folder; skip (or fail under CI) when it is missing."""
    path = fixtures_root() / relative
    if not path.exists():
        message = f"fixture {path} not found (set ADAGEOVLN_FIXTURES to the shared/fixtures folder)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(autouse=True)
def _deterministic_torch():
    torch.manual_seed(0)
    yield


@pytest.fixture
def one_torch_thread():
    """Run a test with one intra-op thread (small ops oversubscribe badly on a shared 2-core
    machine); restores the previous count."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A built world folder: 2 val_unseen houses, 3 R2R paths, 1 instruction each (3 episodes)."""
    from adageovln.envs.world.build import SplitSizes, WorldBuildConfig, build_world

    out = tmp_path_factory.mktemp("world")
    cfg = WorldBuildConfig(train_houses=1, val_unseen_houses=2, r2r_paths=SplitSizes(0, 0, 3),
                           rxr_paths=SplitSizes(0, 0, 0), r2r_instructions_per_path=1)
    build_world(out, cfg, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    from eval_support import save_tiny_checkpoint

    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny")
