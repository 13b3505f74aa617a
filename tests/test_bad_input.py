"""Bad input through the real `adageovln` command: one line on stderr, exit status 2, no traceback,
nothing written and nothing earlier lost (issue 19's list, case by case).

Every case runs `python -m adageovln.cli ...` in a fresh folder that already holds an earlier run
(`runs/earlier`); after the command the folder must be byte for byte what it was. The cases fail
fast (before any model is loaded where the input allows), so the table stays cheap.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import shutil
import socket
import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
from eval_support import cli_env, python_cli

EARLIER = {"runs/earlier/episodes.rank0of1.jsonl": '{"episode_id": "1", "metrics": {"success": 1.0}}\n',
           "runs/earlier/config.json": '{"retention": "full"}\n'}


@dataclass
class Setup:
    """What one case needs: the paths it may use, made in its own folder."""

    root: Path
    checkpoint: Path  # a tiny policy checkpoint (read only: copy it to damage it)
    world: Path  # a tiny built world (read only: copy it to change it)

    def copy_checkpoint(self, name: str = "ckpt") -> Path:
        return Path(shutil.copytree(self.checkpoint, self.root / name))

    def edit_checkpoint_config(self, **changes) -> Path:
        folder = self.copy_checkpoint()
        config = json.loads((folder / "config.json").read_text())
        for key, value in changes.items():
            target = config
            *parents, leaf = key.split(".")
            for part in parents:
                target = target[part]
            target[leaf] = value
        (folder / "config.json").write_text(json.dumps(config))
        return folder

    def world_with_episode(self, **changes) -> Path:
        """A copy of the world whose first val_unseen episode has `changes` (JSON values)."""
        folder = Path(shutil.copytree(self.world, self.root / "world"))
        path = folder / "r2r" / "val_unseen" / "val_unseen.json.gz"
        with gzip.open(path, "rt") as f:
            data = json.load(f)
        data["episodes"][0].update(changes)
        with gzip.open(path, "wt") as f:
            json.dump(data, f)
        return folder

    def write(self, name: str, text: str) -> Path:
        path = self.root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        return path

    def eval(self, *flags: str, checkpoint: Path | None = None, world: Path | None = None) -> list[str]:
        return ["eval", "--checkpoint", str(checkpoint or self.checkpoint), "--data-dir", str(world or self.world),
                "--num-episodes", "1", "--max-steps", "2", "--threads", "1", "--workers", "1", "--no-progress",
                "--out", str(self.root / "runs" / "new"), *flags]


@dataclass
class Case:
    name: str
    argv: Callable[[Setup], list[str]]
    names: str  # what stderr must mention (the input)
    env: dict[str, str] | None = None


def _traj(positions, distances, **extra) -> str:
    return json.dumps({"episode_id": "1", "positions": positions, "distance_to_goal": distances, "stop": True, **extra})


def _truncate_weights(s: Setup) -> Path:
    folder = s.copy_checkpoint()
    data = (folder / "model.safetensors").read_bytes()
    (folder / "model.safetensors").write_bytes(data[: len(data) // 2])
    return folder


def _random_weights(s: Setup) -> Path:
    folder = s.copy_checkpoint()
    (folder / "model.safetensors").write_bytes(os.urandom(4096))
    return folder


def _list_config(s: Setup) -> Path:
    folder = s.copy_checkpoint()
    (folder / "config.json").write_text("[1, 2, 3]")
    return folder


def _synthetic(s: Setup) -> Path:
    from adageovln.data.synthetic_trajectories import write_synthetic

    write_synthetic(s.root / "traj", num_trajectories=1, frames=4, size=64)
    return s.root / "traj"


def _busy_port(s: Setup) -> list[str]:
    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    s.held = holder  # closed when the case ends
    return ["serve", "--checkpoint", str(s.checkpoint), "--port", str(holder.getsockname()[1])]


CASES = [
    # 1. the shipped checkpoint: a bad override names the variable
    Case("eval: $ADAGEOVLN_CHECKPOINT names no checkpoint",
         lambda s: ["eval", "--data-dir", str(s.world), "--out", str(s.root / "runs" / "new"), "--no-progress"],
         "ADAGEOVLN_CHECKPOINT", env={"ADAGEOVLN_CHECKPOINT": "/nonexistent/policy"}),
    # 3. a failed start writes nothing (the corrected command is then accepted as is)
    Case("eval --retention bogus", lambda s: s.eval("--retention", "bogus"), "bogus"),
    Case("eval --retention bogus into an earlier run", lambda s: [*s.eval("--retention", "bogus"), "--out",
                                                                  str(s.root / "runs" / "earlier")], "bogus"),
    Case("eval: a damaged episodes file, as a torchrun rank", lambda s: s.eval(world=_damaged_episodes(s)),
         "val_unseen.json.gz", env={"RANK": "0", "WORLD_SIZE": "1"}),
    Case("eval --backend habitat without habitat", lambda s: s.eval("--backend", "habitat"), "habitat-sim"),
    # 4. one line instead of a traceback
    Case("metrics: a missing file", lambda s: ["metrics", "--trajectories", str(s.root / "absent.jsonl")], "absent.jsonl"),
    Case("metrics: not JSON", lambda s: ["metrics", "--trajectories", str(s.write("t.jsonl", "{oops\n"))], "t.jsonl:1"),
    Case("metrics: a record without positions",
         lambda s: ["metrics", "--trajectories", str(s.write("t.jsonl", '{"episode_id": "1"}\n'))], "positions"),
    Case("metrics: an episode missing from the gt file",
         lambda s: ["metrics", "--trajectories", str(s.write("t.jsonl", _traj([[0, 0, 0]], [1.0], episode_id="999") + "\n")),
                    "--gt", str(s.world / "r2r" / "val_unseen" / "val_unseen_gt.json.gz")], "not in gt file"),
    Case("world build --config with an unknown key",
         lambda s: ["world", "build", "--out", str(s.root / "w"), "--config", str(s.write("w.json", '{"train_house": 2}'))],
         "did you mean 'train_houses'"),
    Case("serve: a public address without a key",
         lambda s: ["serve", "--checkpoint", str(s.checkpoint), "--host", "0.0.0.0"], "API key",
         env={"ADAGEOVLN_API_KEY": ""}),
    Case("serve: a busy port", _busy_port, "another --port"),
    Case("serve: a random model.safetensors", lambda s: ["serve", "--checkpoint", str(_random_weights(s)), "--port", "0"],
         "model.safetensors"),
    Case("serve --max-sessions 0", lambda s: ["serve", "--checkpoint", str(s.checkpoint), "--max-sessions", "0"],
         "max_sessions"),
    Case("eval --config with an unknown key",
         lambda s: [*s.eval(), "--config", str(s.write("c.json", '{"retension": "full"}'))], "did you mean 'retention'"),
    Case("eval --config with a wrong type", lambda s: [*s.eval(), "--config", str(s.write("c.json", '{"max_steps": "five"}'))],
         "max_steps: expected an integer"),
    Case("eval: a truncated model.safetensors", lambda s: s.eval(checkpoint=_truncate_weights(s)), "model.safetensors"),
    Case("eval: a random model.safetensors", lambda s: s.eval(checkpoint=_random_weights(s)), "model.safetensors"),
    Case("eval: a checkpoint config.json that is a list", lambda s: s.eval(checkpoint=_list_config(s)), "config.json"),
    Case("eval: num_hidden_layers -3",
         lambda s: s.eval(checkpoint=s.edit_checkpoint_config(**{"vlm.text_config.num_hidden_layers": -3})),
         "num_hidden_layers"),
    # 5. config values are type-checked, naming file and field
    Case("eval: fusion.hidden_size 'two hundred'",
         lambda s: s.eval(checkpoint=s.edit_checkpoint_config(**{"fusion.hidden_size": "two hundred"})),
         "hidden_size: expected an integer"),
    Case("eval: gfm_included 'yes'", lambda s: s.eval(checkpoint=s.edit_checkpoint_config(gfm_included="yes")),
         "gfm_included: expected true or false"),
    # 6. world build validates its counts and its --out
    Case("world build: negative path counts",
         lambda s: ["world", "build", "--out", str(s.root / "w"), "--r2r-val-unseen-paths", "-3"], "val_unseen paths"),
    Case("world build: 0 houses", lambda s: ["world", "build", "--out", str(s.root / "w"), "--val-unseen-houses", "0"],
         "val_unseen_houses"),
    Case("world build into an earlier run", lambda s: ["world", "build", "--out", str(s.root / "runs" / "earlier")],
         "--overwrite"),
    # 7. non-finite or non-navigable positions are refused at load, naming the episode
    Case("eval: a NaN goal", lambda s: s.eval(world=s.world_with_episode(goals=[{"position": [float("nan"), 0, 1]}])),
         "(id 1) field 'goals[0].position'"),
    Case("eval: a NaN start", lambda s: s.eval(world=s.world_with_episode(start_position=[1.0, 0.0, float("nan")])),
         "(id 1) field 'start_position'"),
    Case("eval: a goal outside the house",
         lambda s: s.eval(world=s.world_with_episode(goals=[{"position": [-40.0, 0.0, -40.0], "radius": 3.0}])),
         "episode 1: goal position"),
    Case("metrics: a NaN position",
         lambda s: ["metrics", "--trajectories", str(s.write("t.jsonl", _traj([[0, 0, 0], [float("nan"), 0, 0]], [1, 1])))],
         "'positions'"),
    Case("metrics: an empty file", lambda s: ["metrics", "--trajectories", str(s.write("t.jsonl", ""))], "no trajectory records"),
    # 8. grow-policy keeps Qwen3.5's layer pattern and never overwrites a folder
    Case("grow-policy --add-layers 3",
         lambda s: ["grow-policy", str(s.checkpoint), str(s.root / "grown"), "--add-layers", "3"], "--add-layers"),
    Case("grow-policy into an earlier run",
         lambda s: ["grow-policy", str(s.checkpoint), str(s.root / "runs" / "earlier")], "exists"),
    # 9. the sub-goal loss needs trajectories that carry its targets
    Case("train --subgoal-weight on trajectories without subgoal_rooms",
         lambda s: ["train", "--preset", "tiny", "--data", str(_synthetic(s)), "--out", str(s.root / "runs" / "new"),
                    "--subgoal-weight", "1"], "subgoal_rooms"),
]


def _damaged_episodes(s: Setup) -> Path:
    folder = Path(shutil.copytree(s.world, s.root / "world"))
    (folder / "r2r" / "val_unseen" / "val_unseen.json.gz").write_bytes(b"not gzip at all")
    return folder


def _tree(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_one_line_exit_2_and_nothing_is_written_or_lost(case, tiny_checkpoint, tiny_world, tmp_path):
    setup = Setup(tmp_path, tiny_checkpoint, tiny_world)
    for name, text in EARLIER.items():
        setup.write(name, text)
    argv = case.argv(setup)
    before = _tree(tmp_path)
    env = {**cli_env(), "ADAGEOVLN_DATA": str(tmp_path / "data"), **(case.env or {})}
    try:
        done = subprocess.run(python_cli(*argv), env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120,
                              check=False)
    finally:
        if hasattr(setup, "held"):
            setup.held.close()
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(lines) == 1, done.stderr
    assert lines[0].startswith(f"adageovln {argv[0]}: ") and case.names in lines[0], lines[0]
    assert _tree(tmp_path) == before  # nothing written by the failed start, nothing earlier lost


def test_debug_shows_the_traceback_of_bad_input(tmp_path):
    done = subprocess.run(python_cli("--debug", "metrics", "--trajectories", str(tmp_path / "absent.jsonl")),
                          env=cli_env(), capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 1 and "Traceback" in done.stderr and "DatasetNotFound" in done.stderr
