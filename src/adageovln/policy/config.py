"""The policy's configuration (saved as the checkpoint's `config.json`, loaded strictly)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adageovln.config import config_from_dict, read_json
from adageovln.constants import SUBGOAL_FIELDS
from adageovln.errors import CheckpointError, CheckpointNotFound
from adageovln.fusion import FusionConfig

POLICY_CONFIG = "config.json"
DTYPES = ("float32", "bfloat16", "float16")
# Sizes of the VLM (`vlm`, `vlm.text_config`, `vlm.vision_config`) that must be positive integers
# where given; transformers does not check them, and a bad one fails deep inside model building.
VLM_SIZES = ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
             "num_key_value_heads", "head_dim", "depth", "num_heads", "out_hidden_size", "patch_size",
             "linear_num_key_heads", "linear_num_value_heads", "linear_key_head_dim", "linear_value_head_dim")


@dataclass
class PolicyConfig:
    """What to build a policy from.

    - `vlm_preset`: the preset it came from (`tiny`, `small`, `full`) or `custom`.
    - `vlm`: the complete `Qwen3_5Config` dictionary (the architecture, rebuilt exactly on load).
    - `fusion`: the `FusionConfig` dictionary.
    - GFM (frozen, never trained here), one of: `gfm_included` (weights in the folder's `gfm/`,
      for small models), `gfm_path` (a GFM checkpoint folder referenced by path, e.g. VGGT-1B),
      or `gfm_preset` alone (a randomly initialised GFM of that preset; tests and benchmarks).
    - `dtype`: parameter dtype of VLM and fusion.
    - `subgoal_classes`: size of the auxiliary sub-goal head (a linear map of each turn's decision
      state to a per-frame route target, `adageovln.envs.world.subgoals`; 0 = none). It is a
      training signal only: the actions stay the argmax of the language-model head.
    - `subgoal_target`: what that head predicts, a key of `SUBGOAL_FIELDS`: "rooms" (the room the
      route enters next), "room_words" (the same, scored by the language-model head's logits of the
      room names: `adageovln.policy.room_words`), "turns" (the turns still needed to face the route
      ahead), "distance" (the geodesic distance to the goal, binned), "here" (the room the agent
      stands in), "goal_view" (whether the frame sees the instruction's goal landmark within 3 m) or
      "door_next" (whether the doorway in view opens into the route's next room type).
    - `subgoal_words`: for "room_words", the names of each class's room (the world's
      `ROOM_NAMES`, saved so that the head is rebuilt from the checkpoint alone); empty otherwise.
    - `match_head`: an auxiliary two-class head at each turn's decision state telling the window's
      own instruction (1) from another path's (0) (`adageovln.training.instruction_match`); a
      training signal only, like the sub-goal head.
    """

    vlm_preset: str
    vlm: dict
    fusion: dict
    gfm_preset: str | None = None
    gfm_path: str | None = None
    gfm_included: bool = False
    dtype: str = "float32"
    subgoal_classes: int = 0
    subgoal_target: str = "rooms"
    subgoal_words: list = dataclasses.field(default_factory=list)
    match_head: bool = False

    def __post_init__(self) -> None:
        if self.dtype not in DTYPES:
            raise ValueError(f"PolicyConfig.dtype must be one of {DTYPES}, got {self.dtype!r}")
        if isinstance(self.subgoal_classes, bool) or not isinstance(self.subgoal_classes, int) or self.subgoal_classes < 0:
            raise ValueError(f"PolicyConfig.subgoal_classes must be an integer >= 0 (0 = no sub-goal head), "
                             f"got {self.subgoal_classes!r}")
        if self.subgoal_target not in SUBGOAL_FIELDS:
            raise ValueError(f"PolicyConfig.subgoal_target must be one of {sorted(SUBGOAL_FIELDS)}, "
                             f"got {self.subgoal_target!r}")
        FusionConfig.from_dict(self.fusion, "fusion")  # validate early
        for part, sizes in (("vlm", self.vlm), ("vlm.text_config", self.vlm.get("text_config")),
                            ("vlm.vision_config", self.vlm.get("vision_config"))):
            for key in VLM_SIZES:
                value = sizes.get(key) if isinstance(sizes, dict) else None
                if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                    raise ValueError(f"{part}.{key} must be a positive integer, got {value!r}")

    @property
    def fusion_config(self) -> FusionConfig:
        return FusionConfig.from_dict(self.fusion)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "PolicyConfig") -> PolicyConfig:
        """Strict and typed (`adageovln.config.config_from_dict`)."""
        return config_from_dict(cls, data, where)

    def save(self, folder: str | Path) -> None:
        (Path(folder) / POLICY_CONFIG).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, folder: str | Path) -> PolicyConfig:
        path = Path(folder) / POLICY_CONFIG
        if not path.is_file():
            raise CheckpointNotFound(f"{path} not found; is {folder} an AdaGeoVLN policy checkpoint "
                                     "(a folder written by AdaGeoVLNPolicy.save_pretrained)?")
        return cls.from_dict(read_json(path, "the policy's PolicyConfig JSON object", CheckpointError), str(path))
