"""Where the shipped checkpoint is found, and what identifies a checkpoint (`adageovln.checkpoints`)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from adageovln.checkpoints import CHECKPOINT_ENV, checkpoint_digest, resolve_checkpoint, shipped_checkpoint
from adageovln.errors import CheckpointNotFound

REPO_ROOT = Path(__file__).resolve().parents[1]


def test_the_shipped_checkpoint_is_found_from_any_folder_and_the_variable_overrides_it(tiny_checkpoint, tmp_path,
                                                                                       monkeypatch):
    monkeypatch.delenv(CHECKPOINT_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    assert shipped_checkpoint() == REPO_ROOT / "checkpoints" / "small" == resolve_checkpoint(None)
    monkeypatch.setenv(CHECKPOINT_ENV, str(tiny_checkpoint))
    assert shipped_checkpoint() == tiny_checkpoint.resolve()
    monkeypatch.setenv(CHECKPOINT_ENV, str(tmp_path / "absent"))
    with pytest.raises(CheckpointNotFound, match=CHECKPOINT_ENV):
        shipped_checkpoint()
    with pytest.raises(CheckpointNotFound, match="holds no config.json"):
        resolve_checkpoint(tmp_path)


def test_the_digest_is_the_content_not_the_notes(tiny_checkpoint, tmp_path):
    copy = Path(shutil.copytree(tiny_checkpoint, tmp_path / "copy"))
    assert checkpoint_digest(copy) == checkpoint_digest(tiny_checkpoint)
    (copy / "README.md").write_text("notes about the checkpoint\n")
    assert checkpoint_digest(copy) == checkpoint_digest(tiny_checkpoint)
    (copy / "processor_config.json").write_text((copy / "processor_config.json").read_text().replace("8", "7", 1))
    assert checkpoint_digest(copy) != checkpoint_digest(tiny_checkpoint)
