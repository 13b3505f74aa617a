"""Training checkpoints: the model's `save_pretrained` layout plus the training state, atomically.

Layout of a run folder::

    {run}/run_config.json                 the training config (resume refuses a different one)
    {run}/log.jsonl                       one JSON line per logged step / validation
    {run}/checkpoints/step_00000120/
        model/                            save_pretrained layout (loadable on its own)
        training_state.pt                 optimizer, scheduler, RNG states, data position, step
        manifest.json                     format version, step, config fingerprint, sha256 per file
    {run}/checkpoints/latest              name of the newest complete checkpoint

A checkpoint is written into a hidden temporary folder, its manifest last, then renamed into
place, and `latest` is replaced atomically after that: a kill at any moment leaves the previous
checkpoint intact. Loading verifies every file's hash and the config fingerprint, so a corrupt,
truncated or incompatible checkpoint is one clear error naming the file and the fix. The training
state is read with `torch.load(weights_only=True)` (tensors, numbers, strings, lists, dicts only).
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
STATE_FILE = "training_state.pt"
MODEL_DIR = "model"
LATEST = "latest"
RUN_CONFIG = "run_config.json"


class CheckpointError(RuntimeError):
    """A training checkpoint that cannot be resumed from (corrupt, incomplete or incompatible)."""


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _fsync_tree(folder: Path) -> None:
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            with open(path, "rb") as f:
                os.fsync(f.fileno())


# cadence settings that do not change what a run computes: a resume may change them
VOLATILE_KEYS = frozenset({"log_every", "save_every", "val_every", "keep"})


# LoopConfig.dtype ("fp32" / "bf16" / "auto") replaced the boolean LoopConfig.bf16: a loop config
# is fingerprinted in the old form where one exists, so runs started before the rename still resume
LEGACY_LOOP_DTYPE = {"fp32": False, "bf16": True}


# fields added to run configs after runs were started, with the default that leaves a run as it
# was: fingerprinted only when set otherwise, so those runs still resume
LATER_FIELD_DEFAULTS = {"init_processor": {}, "subgoal_weight": 0.0, "subgoal_target": "rooms",
                        "weighted_windows_only": False, "match_weight": 0.0, "match_fraction": 0.5,
                        "match_negatives": "both", "match_delay": 4, "text_layers": "hybrid",
                        "room_hints": False, "room_weight": 1.0, "step_hints": False,
                        "room_source": "here", "data_weights": []}


def _stable(config):
    if isinstance(config, dict):
        out = {k: _stable(v) for k, v in config.items()
               if k not in VOLATILE_KEYS and not (k in LATER_FIELD_DEFAULTS and v == LATER_FIELD_DEFAULTS[k])}
        if "max_steps" in out and out.get("dtype") in LEGACY_LOOP_DTYPE:  # a LoopConfig
            out["bf16"] = LEGACY_LOOP_DTYPE[out.pop("dtype")]
        return out
    return config


def fingerprint(config: dict) -> str:
    """sha256 of the canonical JSON of a run config without its `VOLATILE_KEYS` (logging, saving
    and validation cadence): what must not change on resume."""
    return hashlib.sha256(json.dumps(_stable(config), sort_keys=True, default=str).encode()).hexdigest()


def rng_state() -> dict[str, Any]:
    """The global RNG states that training touches (python, torch CPU, CUDA if present)."""
    state: dict[str, Any] = {"python": list(_python_state()), "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _python_state():
    version, internal, gauss = random.getstate()
    return version, list(internal), gauss


def set_rng_state(state: dict[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


@dataclass
class Resumed:
    """What `load_checkpoint` restored: the step reached and the saved extra state."""

    step: int
    folder: Path
    extra: dict[str, Any]


class CheckpointManager:
    """Saves and restores checkpoints of one run folder (see module doc).

    `config`: the run's config dictionary; its fingerprint is stored in every manifest and
    checked on resume. `keep`: how many complete checkpoints to keep (older ones are deleted).
    """

    def __init__(self, run_dir: str | Path, config: dict, keep: int = 2) -> None:
        self.run_dir = Path(run_dir)
        self.dir = self.run_dir / "checkpoints"
        self.config = config
        self.fingerprint = fingerprint(config)
        self.keep = max(1, keep)

    # ------------------------------------------------------------------ run config
    def start(self, resume: bool) -> None:
        """Create the run folder (fresh) or check it matches this config (resume)."""
        path = self.run_dir / RUN_CONFIG
        if path.is_file():
            try:
                saved = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise CheckpointError(f"{path}: not valid JSON ({exc}); the run folder is damaged") from exc
            if not resume:
                raise CheckpointError(
                    f"{self.run_dir} already holds a run; pass --resume to continue it or choose a new --out folder"
                )
            if fingerprint(saved) != self.fingerprint:
                diff = _diff(_stable(saved), _stable(self.config))
                raise CheckpointError(
                    f"{self.run_dir}: --resume with a different config than the run was started with "
                    f"({'; '.join(diff[:8])}); resume with the same flags or start a new run"
                )
        elif resume and self.latest() is not None:
            raise CheckpointError(f"{path} is missing; {self.run_dir} is not a complete run folder")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(RUN_CONFIG + ".tmp")
        tmp.write_text(json.dumps(self.config, indent=2, sort_keys=True, default=str) + "\n")
        os.replace(tmp, path)

    # ------------------------------------------------------------------ save
    def save(self, step: int, save_model, training_state: dict[str, Any]) -> Path:
        """Write checkpoint `step`: `save_model(folder)` writes the model's save_pretrained layout."""
        self.dir.mkdir(parents=True, exist_ok=True)
        name = f"step_{step:08d}"
        final = self.dir / name
        tmp = self.dir / f".{name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        save_model(tmp / MODEL_DIR)
        torch.save({**training_state, "step": step}, tmp / STATE_FILE)
        files = {str(p.relative_to(tmp)): _sha256(p) for p in sorted(tmp.rglob("*")) if p.is_file()}
        manifest = {"format_version": FORMAT_VERSION, "step": step, "config_fingerprint": self.fingerprint, "files": files}
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        _fsync_tree(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        latest_tmp = self.dir / (LATEST + ".tmp")
        latest_tmp.write_text(name + "\n")
        os.replace(latest_tmp, self.dir / LATEST)
        self._prune()
        return final

    def _prune(self) -> None:
        done = sorted(p for p in self.dir.glob("step_*") if p.is_dir())
        for old in done[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)

    # ------------------------------------------------------------------ load
    def latest(self) -> Path | None:
        pointer = self.dir / LATEST
        if not pointer.is_file():
            return None
        return self.dir / pointer.read_text().strip()

    def latest_step(self) -> int | None:
        """The step the latest checkpoint's manifest names, its files not verified (cheap); None
        when there is no checkpoint, or its manifest cannot be read (`load` then says why)."""
        folder = self.latest()
        try:
            return int(json.loads((folder / MANIFEST).read_text())["step"]) if folder is not None else None
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def same_config(self) -> bool:
        """Whether the run folder's saved config has this manager's fingerprint (False when there is
        none or it cannot be read: `start` then says why)."""
        try:
            return fingerprint(json.loads((self.run_dir / RUN_CONFIG).read_text())) == self.fingerprint
        except (OSError, ValueError):
            return False

    def verify(self, folder: Path) -> dict:
        """The manifest of a checkpoint folder after checking version, fingerprint and hashes."""
        manifest_path = folder / MANIFEST
        if not folder.is_dir():
            raise CheckpointError(f"checkpoint {folder} does not exist; the run folder is damaged (its `latest` points to it)")
        if not manifest_path.is_file():
            raise CheckpointError(f"{folder}: no {MANIFEST}; the checkpoint is incomplete. Delete it to resume from an older one")
        try:
            manifest = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{manifest_path}: not valid JSON ({exc}); the checkpoint is corrupt") from exc
        if manifest.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(
                f"{folder}: checkpoint format {manifest.get('format_version')!r}, this version reads {FORMAT_VERSION}"
            )
        if manifest.get("config_fingerprint") != self.fingerprint:
            raise CheckpointError(
                f"{folder} was written by a run with a different config; resume with that run's flags "
                "(see run_config.json) or start a new run"
            )
        for rel, digest in manifest["files"].items():
            path = folder / rel
            if not path.is_file():
                raise CheckpointError(f"{folder}: file {rel} listed in the manifest is missing; the checkpoint is incomplete")
            if _sha256(path) != digest:
                raise CheckpointError(f"{path}: content does not match its sha256 in {MANIFEST}; the file is corrupt")
        return manifest

    def load(self, load_model, folder: Path | None = None) -> Resumed:
        """Verify and read checkpoint `folder` (default: the latest): `load_model(model_folder)`
        restores the weights; returns the step and the saved training state."""
        folder = folder or self.latest()
        if folder is None:
            raise CheckpointError(f"{self.dir}: no checkpoint to resume from; run without --resume to start")
        manifest = self.verify(folder)
        try:
            state = torch.load(folder / STATE_FILE, map_location="cpu", weights_only=True)
        except Exception as exc:  # many exception types for damaged pickles; one clear message
            raise CheckpointError(f"{folder / STATE_FILE}: cannot read the training state ({type(exc).__name__}: {exc})") from exc
        if state.get("step") != manifest["step"]:
            raise CheckpointError(f"{folder}: training state step {state.get('step')} != manifest step {manifest['step']}")
        load_model(folder / MODEL_DIR)
        return Resumed(int(manifest["step"]), folder, state)


def _diff(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f"{prefix}{key}.")
        elif json.dumps(a, sort_keys=True, default=str) != json.dumps(b, sort_keys=True, default=str):
            out.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return out
