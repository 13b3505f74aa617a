"""What one evaluation run is: `EvalConfig` (saved as the run folder's `config.json`, loaded strictly).

Defaults are the main job: the shipped small checkpoint (`adageovln.checkpoints`) on the built-in
world's R2R-CE val_unseen split, navigation retention at the 900K preset (scaled to the GFM's
tokens per frame, see `adageovln.memory.budgets`), VLN-CE's 500-step limit and no forced STOP.

Data folder: `$ADAGEOVLN_DATA` if set, else `data/` under the current directory. The built-in
world's evaluation split lives in `{data}/world_eval` (built on first use, see `world_data`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adageovln.checkpoints import checkpoint_digest, resolve_checkpoint
from adageovln.config import config_from_dict, load_config, save_config
from adageovln.constants import MAX_STEPS
from adageovln.evaluation.instructions import INSTRUCTION_SOURCES

SHIPPED_CHECKPOINT = "the shipped small checkpoint"  # what a `checkpoint` of None is, in messages
DATA_ENV = "ADAGEOVLN_DATA"
DEFAULT_DATA_DIR = "data"
WORLD_EVAL_FOLDER = "world_eval"
EPISODE_SELECTIONS = ("spread", "first", "houses")  # how `num_episodes` of a split are chosen
MAIN_JOB_EPISODES = 20  # the default run: about 3 minutes on a 2-core CPU (2 workers) with the shipped checkpoint
BACKENDS = ("world", "habitat")

# Fields that say where and how a run is executed, not what it measures: left out of the hash,
# so a resumed or sharded run of the same evaluation has the same config hash.
_EXECUTION_FIELDS = ("output_dir", "progress", "device", "threads", "workers", "view_episodes")
# fields added after runs were recorded, with the default that leaves a run as it was: hashed only
# when set otherwise, so those runs still resume
_LATER_DEFAULTS = {"room_oracle": False, "paths": None, "stop_after_forward": 0, "turn_when_blocked": False,
                   "route_distance_model": None, "route_distance_factor": 1.0, "goal_room_words": None,
                   "goal_room_calls": 4, "goal_room_threshold": 0.5, "goal_room_after": 0.0,
                   "goal_detector": None, "goal_detector_threshold": 0.5, "goal_detector_calls": 2,
                   "goal_detector_room": True}


def data_root() -> Path:
    """`$ADAGEOVLN_DATA`, else `./data`."""
    return Path(os.environ.get(DATA_ENV) or DEFAULT_DATA_DIR)


@dataclass
class EvalConfig:
    """One evaluation: checkpoint × backend × dataset/split × retention/budget × fusion variant.

    - `checkpoint`: a policy folder (`AdaGeoVLNPolicy.save_pretrained`); None: the shipped small
      checkpoint (`adageovln.checkpoints.shipped_checkpoint`). The command line stores it as an
      absolute path, so a run folder's config.json works from any directory. What identifies the
      checkpoint in the config hash is its content digest, not the path's spelling:
      `checkpoint_sha256`, which the command line and the run folder's config.json hold (so that a
      run can be merged and compared after its checkpoint moved), or else the digest of the folder.
    - `fusion`: the fusion mapping the checkpoint must have (`none`, `single_deep`, `deep_x3`,
      `hierarchical`), checked on load; None accepts the checkpoint's own. A fusion variant is a
      separately trained checkpoint (paper Table III), never switched at inference.
    - `backend`: `world` (built-in) or `habitat` (optional extra); `data_dir`: the dataset root
      (None: the built-in world's evaluation folder, built on first use; for habitat the
      `data/datasets` root).
    - `retention`: a name of `adageovln.memory.RETENTION_POLICIES`; `budget`: a preset (`600K`,
      `800K`, `900K`, `1.2M`, scaled to the GFM's tokens per frame) or an int layer-token total
      (None: the policy's default); `budget_profile`: per-layer split (None: the policy's default).
    - `paths`: only the episodes of the split's reference paths [start, stop) (file order, as
      `collect-trajectories --paths` counts them; stop None = to the end), before `num_episodes`
      and `episode_selection` choose among them; None (default) = every path. The closed loop on
      the train paths a policy was trained on is `split="train", paths=(0, N)`.
    - `num_episodes`: how many episodes of the split are run (before sharding); None = all.
    - `episode_selection`: which ones: `spread` (indices i·len/N, the default: a split lists a
      path's instructions next to each other), `first` (file order, as runs before it existed) or
      `houses` (every scene's share of N as equal as can be, spread evenly inside each scene).
      `spread` can miss scenes where the file interleaves them: world_v2's val_unseen lists path
      p in house p mod 16, and 100 of its 480 episodes by `spread` come from 10 of the 16 houses.
    - `force_stop_at`: replace the action by STOP at this step (JanusVLN's protocol deviation);
      None (default) follows VLN-CE: hitting `max_steps` without STOP is a failure.
    - `stop_threshold`: a labelled decision rule beside the paper's argmax (None): STOP exactly when
      the policy's P(STOP) is at least this value, else the best other action (`Agent`); tune it
      on another split than the one reported. `math.inf` never stops: a diagnostic run whose
      episode records (`p_stop`, `stop_won` per call) score every STOP rule exactly
      (`evaluation.stop_rules`), as the agent's walk until a rule's STOP is the never-stopping one.
    - `stop_after_forward`: a labelled decision rule beside the argmax (0: off): STOP is ruled out
      until the agent has taken this many MOVE_FORWARD actions (`Agent`); tune it on another split.
    - `turn_when_blocked`: a labelled decision rule beside the argmax (False: off): after a
      MOVE_FORWARD that left the view unchanged (the agent bumped into something), the next call
      may not answer MOVE_FORWARD first (`Agent`). Records count such calls (`blocked_calls`).
    - `route_distance_model`: a labelled decision rule beside the argmax (None: off): the JSON
      file of a `policy.route_distance.RouteDistanceModel` (`adageovln fit-route-distance`, fitted
      on a training split); each call answers STOP once the agent's dead-reckoned odometry (path
      walked, or straight-line distance from the start: the model's target) reaches
      `route_distance_factor` × what the model predicts from the instruction (`Agent`). Records
      keep that budget (`route_budget_m`). The command line stores the path as an absolute one.
    - `goal_room_words`: a labelled decision rule beside the argmax (None: off), for a policy with a
      sub-goal head of the room it stands in (target "here"): the JSON file of a
      `policy.goal_room.GoalRoomWords` (`adageovln goal-room-words`); each call answers STOP once the
      head has given the goal's room type (the room the instruction names last) at least
      `goal_room_threshold` at each of the last `goal_room_calls` calls, and the odometry has reached
      `goal_room_after` × the route-distance model's prediction (0: from the first call; > 0 needs
      `route_distance_model`, whose own STOP at its factor stays). Records keep the class
      (`goal_room_class`). The command line stores the path as an absolute one.
    - `goal_detector`: a labelled decision rule beside the argmax (None: off): the folder of a
      `policy.goal_detector.GoalDetector` (`adageovln train-goal-detector`); each call answers STOP
      once its P(the instruction's goal landmark in view up close), times P(standing in the room
      type the instruction names last) with `goal_detector_room`, has reached
      `goal_detector_threshold` at each of the last `goal_detector_calls` calls. Records keep the
      phrase and room (`goal_phrase`, `goal_detector_room`) and both Ps of every call
      (`goal_detector_p`, `goal_detector_room_p`). The command line stores the path as an absolute one.
    - `instruction`: which instruction each episode reads: `own` (the protocol) or `other_path`
      (the instruction of another path in the same house, `evaluation.instructions`): a language
      control, compared with the `own` run by `adageovln compare`.
    - `window_turns`: an inference-time change of a dialogue checkpoint's window length (turns per
      dialogue window, re-prefilled with the instruction and memory frames at each window start;
      None: the checkpoint's own `window_turns`). A diagnostic beside the checkpoint's protocol:
      the policy was trained on windows of its own length.
    - `room_oracle`: a diagnostic for a policy with room hints (`train --room-hints`): each
      turn's query names the true room (the built-in world tells it: the room the agent stands in,
      or with `room_source` "next" the room its route enters next) instead of the one the policy
      names; False (default) lets the policy name it, as on a robot. Either way an episode of such
      a policy records `room_accuracy`, how often the named room was right.
    - `camera_preset`: the world's camera (`vlnce_224` when None, `streamvln_640x480`) or, for
      habitat, a habitat preset (`streamvln` when None, `vlnce_224`, `rxr_challenge`, `navila_512`).
    - `view_episodes`: per rank, how many episodes keep the report views (frame thumbnails and the
      per-step frames held by the memory).
    - `memory_sample_every`: how often (steps) the live-tensor bytes are counted on CPU.
    - `threads`: torch CPU threads per process; None = 1 on CPU (the small models gain little from
      intra-op threads, and on a loaded machine two threads per process ran 10x slower than one;
      use torchrun processes to fill the cores).
    - `workers`: local worker processes of `adageovln eval` (ranks of the same sharding as
      torchrun, see `evaluation.workers`); None = one per CPU core on CPU, 1 on a GPU, never more
      than the planned episodes.
    """

    checkpoint: str | None = None
    checkpoint_sha256: str | None = None
    fusion: str | None = None
    backend: str = "world"
    dataset: str = "r2r"
    split: str = "val_unseen"
    data_dir: str | None = None
    retention: str = "navigation"
    budget: str | int | None = "900K"
    budget_profile: str | None = None
    paths: tuple[int, int | None] | None = None
    num_episodes: int | None = MAIN_JOB_EPISODES
    episode_selection: str = "spread"
    max_steps: int = MAX_STEPS
    force_stop_at: int | None = None
    camera_preset: str | None = None
    decoding: str = "scores"
    stop_threshold: float | None = None
    stop_after_forward: int = 0
    turn_when_blocked: bool = False
    route_distance_model: str | None = None
    route_distance_factor: float = 1.0
    goal_room_words: str | None = None
    goal_room_calls: int = 4
    goal_room_threshold: float = 0.5
    goal_room_after: float = 0.0
    goal_detector: str | None = None
    goal_detector_threshold: float = 0.5
    goal_detector_calls: int = 2
    goal_detector_room: bool = True
    window_turns: int | None = None
    room_oracle: bool = False
    instruction: str = "own"
    reuse_history: bool = True
    seed: int = 0
    view_episodes: int = 3
    memory_sample_every: int = 10
    output_dir: str = "runs/main"
    device: str = "auto"
    threads: int | None = None
    workers: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"EvalConfig.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.dataset not in ("r2r", "rxr"):
            raise ValueError(f"EvalConfig.dataset must be 'r2r' or 'rxr', got {self.dataset!r}")
        if self.paths is not None:
            self.paths = tuple(self.paths)
            if (len(self.paths) != 2 or self.paths[0] < 0
                    or (self.paths[1] is not None and self.paths[1] <= self.paths[0])):
                raise ValueError(f"EvalConfig.paths must be (start, stop) with 0 <= start < stop (stop None = to the "
                                 f"end), or None (every path), got {self.paths}")
        if self.num_episodes is not None and self.num_episodes < 1:
            raise ValueError(f"EvalConfig.num_episodes must be >= 1 or None (all), got {self.num_episodes}")
        if self.episode_selection not in EPISODE_SELECTIONS:
            raise ValueError(f"EvalConfig.episode_selection must be one of {EPISODE_SELECTIONS}, got {self.episode_selection!r}")
        if self.max_steps < 1:
            raise ValueError(f"EvalConfig.max_steps must be >= 1, got {self.max_steps}")
        if self.force_stop_at is not None and self.force_stop_at < 1:
            raise ValueError(f"EvalConfig.force_stop_at must be >= 1 or None, got {self.force_stop_at}")
        if self.room_oracle and self.backend != "world":
            raise ValueError("EvalConfig.room_oracle needs the built-in world (backend 'world'), which knows the rooms")
        if self.workers is not None and self.workers < 1:
            raise ValueError(f"EvalConfig.workers must be >= 1 or None (one per CPU core), got {self.workers}")
        if self.memory_sample_every < 1:
            raise ValueError(f"EvalConfig.memory_sample_every must be >= 1, got {self.memory_sample_every}")
        if self.stop_threshold is not None and not (0.0 < self.stop_threshold <= 1.0 or self.stop_threshold == math.inf):
            raise ValueError(f"EvalConfig.stop_threshold must be in (0, 1], inf (never STOP) or None (argmax), "
                             f"got {self.stop_threshold}")
        if self.stop_after_forward < 0:
            raise ValueError(f"EvalConfig.stop_after_forward must be >= 0 (0: off), got {self.stop_after_forward}")
        if not (self.route_distance_factor > 0 and math.isfinite(self.route_distance_factor)):
            raise ValueError(f"EvalConfig.route_distance_factor must be a positive number, got "
                             f"{self.route_distance_factor}")
        if self.goal_room_words is not None:
            from adageovln.policy.goal_room import check_rule_values

            try:  # the rule's own checks (the words file is read when the run starts)
                check_rule_values(self.goal_room_calls, self.goal_room_threshold, self.goal_room_after)
            except ValueError as exc:
                raise ValueError(f"EvalConfig goal_room_*: {exc}") from None
            if self.goal_room_after > 0 and self.route_distance_model is None:
                raise ValueError(f"EvalConfig.goal_room_after={self.goal_room_after:g} is a fraction of the predicted "
                                 "route distance: set route_distance_model too (or goal_room_after 0)")
        if self.goal_detector is not None:
            from adageovln.policy.goal_detector import check_detector_values

            try:
                check_detector_values(self.goal_detector_threshold, self.goal_detector_calls)
            except ValueError as exc:
                raise ValueError(f"EvalConfig goal_detector_*: {exc}") from None
        if self.window_turns is not None and self.window_turns < 1:
            raise ValueError(f"EvalConfig.window_turns must be >= 1 or None (the checkpoint's), got {self.window_turns}")
        if self.instruction not in INSTRUCTION_SOURCES:
            raise ValueError(f"EvalConfig.instruction must be one of {INSTRUCTION_SOURCES}, got {self.instruction!r}")
        if self.decoding not in ("scores", "generate"):
            raise ValueError(f"EvalConfig.decoding must be 'scores' or 'generate', got {self.decoding!r}")
        for name in ("stop_threshold", "stop_after_forward", "turn_when_blocked"):
            if getattr(self, name) not in (None, 0, False) and self.decoding != "scores":
                raise ValueError(f"EvalConfig.{name} needs decoding 'scores' (it rules actions out of the scoring)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "EvalConfig") -> EvalConfig:
        return config_from_dict(cls, data, where)

    def checkpoint_folder(self) -> Path:
        """The checkpoint's absolute folder (the shipped one for None); CheckpointNotFound if absent."""
        return resolve_checkpoint(self.checkpoint)

    def checkpoint_digest(self) -> str:
        """`checkpoint_sha256`, or the digest of the checkpoint folder's files when it is None."""
        return self.checkpoint_sha256 or checkpoint_digest(self.checkpoint_folder())

    def with_checkpoint_digest(self) -> EvalConfig:
        """This config with `checkpoint_sha256` computed afresh from the checkpoint folder."""
        return dataclasses.replace(self, checkpoint_sha256=checkpoint_digest(self.checkpoint_folder()))

    def measured_dict(self) -> dict[str, Any]:
        """The fields that define what is measured (the hashed part): the checkpoint as the digest
        of its files and the data folder as an absolute path, so that any spelling of the same
        inputs is the same evaluation."""
        data = {k: v for k, v in self.to_dict().items() if k not in _EXECUTION_FIELDS and k != "checkpoint_sha256"
                and not (k in _LATER_DEFAULTS and v == _LATER_DEFAULTS[k])}
        data["checkpoint"] = "sha256:" + self.checkpoint_digest()
        if self.data_dir is not None:
            data["data_dir"] = str(Path(self.data_dir).expanduser().resolve())
        return data

    def config_hash(self) -> str:
        """sha256 (first 16 hex digits) of the canonical JSON of `measured_dict()`."""
        text = json.dumps(self.measured_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def save(self, path: str | Path) -> None:
        save_config(self, path)

    @classmethod
    def load(cls, path: str | Path) -> EvalConfig:
        return load_config(cls, path)


def resolve_eval_config(config_file: str | Path | None, overrides: dict[str, Any], resume: bool) -> tuple[EvalConfig, bool]:
    """(EvalConfig, resume): the config file or the defaults, overridden by `overrides` (EvalConfig
    fields, e.g. the `eval` flags given), with the checkpoint, data folder and route-distance model
    made absolute (so the
    run folder's config.json works from any directory). Without a file and an `output_dir` the run
    folder is named after the config and resumed: runs/main for the defaults (or runs/main-<hash>
    when runs/main holds another evaluation, e.g. an older default's)."""
    from adageovln.errors import CheckpointError, ConfigError

    config = EvalConfig.load(config_file) if config_file else EvalConfig()
    data = {**config.to_dict(), **overrides}
    config = EvalConfig.from_dict(data, str(config_file) if config_file else "eval flags")
    config = dataclasses.replace(
        config, checkpoint=None if config.checkpoint is None else str(resolve_checkpoint(config.checkpoint)),
        data_dir=None if config.data_dir is None else str(Path(config.data_dir).expanduser().resolve()),
        route_distance_model=(None if config.route_distance_model is None
                              else str(Path(config.route_distance_model).expanduser().resolve())),
        goal_room_words=(None if config.goal_room_words is None
                         else str(Path(config.goal_room_words).expanduser().resolve())),
        goal_detector=(None if config.goal_detector is None else str(Path(config.goal_detector).expanduser().resolve())),
    ).with_checkpoint_digest()  # afresh: a --config file's digest may be of an older checkpoint
    if "output_dir" not in overrides and not config_file:
        default = EvalConfig(progress=config.progress, device=config.device, threads=config.threads)
        if config.config_hash() == default.config_hash():
            held = Path("runs/main/config.json")
            try:
                other = held.is_file() and EvalConfig.load(held).config_hash() != config.config_hash()
            except (ConfigError, CheckpointError):  # unreadable, or its checkpoint is gone: another evaluation
                other = True
            output_dir = f"runs/main-{config.config_hash()[:8]}" if other else "runs/main"
        else:
            name = f"{config.dataset}-{config.split}-{config.retention}-{config.checkpoint_folder().name}"
            output_dir = f"runs/{name}-{config.config_hash()[:8]}"
        config = dataclasses.replace(config, output_dir=output_dir)
        resume = True
    return config, resume
