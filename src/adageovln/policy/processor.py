"""The policy's processor: image sizes, prompt template, action vocabulary and parser, tokenizer.

Everything the prompt and the actions look like lives here and is saved with the checkpoint
(`processor_config.json` + the tokenizer files), so training, evaluation and serving build the
same prompt.

Prompt (JanusVLN / StreamVLN style, Qwen chat format)::

    <|im_start|>system\\n{system}<|im_end|>\\n<|im_start|>user\\n{task}      ← constant per episode
    {history: " These are your historical observations: " + up to N images}   (omitted at t = 0)
    " You can see " + current image + "."<|im_end|>\\n<|im_start|>assistant\\n

with an image written as `<|vision_start|>` + `<|image_pad|>` × (merged tokens) + `<|vision_end|>`.
The answer is k actions, words (`MOVE_FORWARD TURN_LEFT`) or arrows (`↑←`), then `<|im_end|>`.

Two prompt modes (`ProcessorConfig.prompt_mode`, saved with the checkpoint):

- `per_step` (JanusVLN as released): the prompt above, re-encoded at every step.
- `dialogue` (StreamVLN's streaming dialogue): a window of up to `window_turns` turns shares one
  prefix, the system + task text and up to N memory frames (`sample_history` of the window's
  first step, written with the history template), then one turn per step::

    turn 0:  " You can see " + image + "."<|im_end|>\n<|im_start|>assistant\n{actions}<|im_end|>
    turn i:  \n<|im_start|>user\n + " You can see " + image + "."<|im_end|>\n<|im_start|>assistant\n{actions}<|im_end|>

  so prefix + turn 0 is exactly the per-step prompt of the window's first step, and every later
  step costs one turn on top of the KV/recurrent cache of the window so far. A window starts at
  every frame that is a multiple of its `window_frames` (`window_turns` turns, `window_start`).
  With k = `actions_per_call` > 1 a turn answers k actions and shows every k-th frame (frames 0, k,
  2k, ...); the frames between are streamed through the GFM (`Agent.observe`) and may be memory
  frames, but have no turn, so a window spans `window_turns · k` frames.

  `answer_history` (dialogue only) says what an earlier turn shows as its answer: `shown` (the
  actions chosen, StreamVLN) or `hidden` (`<|im_end|>` alone, every turn alike): the VLM then sees
  its frames but not which actions it took, as the per-step prompt never shows them. Measured on
  the session-10 policy (`docs/training.md`): with the actions shown, its prediction repeats the
  previous action on 50% of the turns of learner-driven trajectories whose teacher labels repeat it
  on 26%, and in the world it spins in place. Hidden answers need k = 1 (the decision is the first
  answer token, nothing of it is fed back).

  With `turn_style` "compact" (dialogue only, for a VLM trained from scratch) a turn drops both chat
  headers::

    turn i:  " You can see " + image + "." + {actions}<|im_end|>

  26 tokens instead of 39 with the compact vocabulary and k = 1.

  Room hints (dialogue only, `room_template` non-empty, e.g. " You are in the {room}."): each
  turn's query names the room the agent stands in (or, `room_source` "next", the room its route
  enters next: " Next: the {room}.") right after its image, one of `room_names`::

    turn i:  ... " You can see " + image + "." + " You are in the" + " kitchen" + "."<|im_end|>\n<|im_start|>assistant\n...

  A room word is then a token of the sequence, the same token the instruction names that room
  with, so attention can find the words that follow it there. The name's first token is a training
  target (the policy learns to say where it is from the frames, `room_weight`); at inference the
  Agent either reads it from its own logits (restricted to the rooms' first tokens) or is told it.

  Step hints (`step_template` non-empty, e.g. " Step {step}."): each turn's query says, right
  before the assistant header, how many steps the episode has taken before this one (the frame's
  index), so a window that starts after re-prefilling still knows how far the agent has come::

    turn i:  ... " You can see " + image + "." (+ room hint) + " Step 17."<|im_end|>\n<|im_start|>assistant\n...
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from adageovln.config import config_from_dict, read_json
from adageovln.constants import ACTION_NAMES, MOVE_FORWARD, ROOM_HINT_FIELDS, STOP, TURN_LEFT, TURN_RIGHT, TURN_STYLES
from adageovln.errors import CheckpointError, CheckpointNotFound
from adageovln.geometry.frames import resize_frames, rgb_to_float
from adageovln.policy.tokenizer import (
    IM_END,
    IM_START,
    IMAGE_PAD,
    VISION_END,
    VISION_START,
    TextTokenizer,
    load_tokenizer,
)

ACTION_WORDS = ACTION_NAMES  # JanusVLN
ACTION_ARROWS = ("STOP", "↑", "←", "→")  # StreamVLN
ACTION_STYLES = {"words": ACTION_WORDS, "arrows": ACTION_ARROWS}
_SEPARATOR = {"words": " ", "arrows": ""}

_ACTION_PATTERN = re.compile(r"MOVE[_ ]FORWARD|TURN[_ ]LEFT|TURN[_ ]RIGHT|STOP|↑|←|→")
_TOKEN_TO_ACTION = {
    "MOVE_FORWARD": MOVE_FORWARD,
    "MOVE FORWARD": MOVE_FORWARD,
    "TURN_LEFT": TURN_LEFT,
    "TURN LEFT": TURN_LEFT,
    "TURN_RIGHT": TURN_RIGHT,
    "TURN RIGHT": TURN_RIGHT,
    "STOP": STOP,
    "↑": MOVE_FORWARD,
    "←": TURN_LEFT,
    "→": TURN_RIGHT,
}

PROCESSOR_CONFIG = "processor_config.json"
PROMPT_MODES = ("per_step", "dialogue")
ANSWER_HISTORIES = ("shown", "hidden")


def parse_actions(text: str, k: int | None = None) -> list[int]:
    """Habitat action ids named in model output, in order, at most `k`.

    Accepts StreamVLN arrows (`↑ ← → STOP`, any number per call) and JanusVLN words
    (`MOVE_FORWARD TURN_LEFT TURN_RIGHT STOP`, also with a space instead of `_`), mixed freely;
    matching is case-sensitive and everything else is ignored. Output with no action at all
    (garbage, empty text) gives `[STOP]`, the documented fallback of both upstream agents.
    """
    found = [_TOKEN_TO_ACTION[m.group(0)] for m in _ACTION_PATTERN.finditer(text)]
    if k is not None:
        found = found[:k]
    return found or [STOP]


@dataclass
class ProcessorConfig:
    """Image sizes, prompt template and action format.

    - `image_size`: (H, W) of the VLM image, multiples of `vlm_patch_size * merge_size`.
    - `gfm_image_size`: (H, W) of the GFM input; None derives it so that its `gfm_patch_size`
      grid equals the VLM's pre-merge patch grid (H / 16 · 14). An explicit value must align.
    - `num_history`: N, the most history frames in a prompt (uniformly sampled).
    - `actions_per_call`: k actions answered per VLM call.
    - `action_style`: "words" (JanusVLN) or "arrows" (StreamVLN).
    - `prompt_mode`: "per_step" (a whole prompt per step) or "dialogue" (turns of a window on one
      cache; see the module docstring); `window_turns`: turns per dialogue window;
      `answer_history`: "shown" or "hidden", what earlier turns of a window show as their answer.
    - `room_template` / `room_names`: room hints (dialogue only; "" = none): the text each turn's
      query carries after its image, with `{room}` the name of a room class (`room_names[c]`, e.g.
      the world's room types in order); `room_source` says which room (`ROOM_HINT_FIELDS`): "here"
      the one the agent stands in, "next" the one its route enters next (in training and under
      `eval --room-oracle` the route is known: a diagnostic of how far the instruction's rooms,
      read perfectly, would take the policy).
    - `turn_style`: "chat" (each turn a user message and an assistant answer) or "compact"
      (dialogue only: a turn is its query text and its answer, no chat headers; `TURN_STYLES`).
    - `step_template`: step hints ("" = none): the text each turn's query ends with, `{step}` the
      index of the turn's frame in the episode (the steps taken before it).
    """

    image_size: tuple[int, int] = (64, 64)
    gfm_image_size: tuple[int, int] | None = None
    vlm_patch_size: int = 16
    temporal_patch_size: int = 2
    merge_size: int = 2
    gfm_patch_size: int = 14
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    num_history: int = 8
    actions_per_call: int = 1
    action_style: str = "words"
    prompt_mode: str = "per_step"
    window_turns: int = 16
    answer_history: str = "shown"
    room_template: str = ""
    room_names: list = field(default_factory=list)
    room_source: str = "here"
    turn_style: str = "chat"
    step_template: str = ""
    system_prompt: str = "You are a helpful assistant."
    task_template: str = (
        "You are an autonomous navigation assistant. Your task is to {instruction} "
        "Devise an action sequence to follow the instruction using the four actions: {actions}."
    )
    history_template: str = " These are your historical observations: {images}."
    current_template: str = " You can see {image}."
    action_help: dict = field(
        default_factory=lambda: {
            "words": "MOVE_FORWARD by 25 centimeters, TURN_LEFT or TURN_RIGHT by 15 degrees, or STOP",
            "arrows": "TURN LEFT (←) or TURN RIGHT (→) by 15 degrees, MOVE FORWARD (↑) by 25 centimeters, or STOP",
        }
    )

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)
        unit = self.vlm_patch_size * self.merge_size
        if len(self.image_size) != 2 or any(v <= 0 or v % unit for v in self.image_size):
            raise ValueError(
                f"ProcessorConfig.image_size {self.image_size} must be (H, W) multiples of "
                f"{unit} (VLM patch {self.vlm_patch_size} × merge {self.merge_size})"
            )
        aligned = self.aligned_gfm_size()
        if self.gfm_image_size is None:
            self.gfm_image_size = aligned
        self.gfm_image_size = tuple(int(v) for v in self.gfm_image_size)
        if self.gfm_image_size != aligned:
            raise ValueError(self._misalignment(aligned))
        if self.action_style not in ACTION_STYLES:
            raise ValueError(f"ProcessorConfig.action_style must be one of {sorted(ACTION_STYLES)}, got {self.action_style!r}")
        if self.prompt_mode not in PROMPT_MODES:
            raise ValueError(f"ProcessorConfig.prompt_mode must be one of {list(PROMPT_MODES)}, got {self.prompt_mode!r}")
        if self.answer_history not in ANSWER_HISTORIES:
            raise ValueError(f"ProcessorConfig.answer_history must be one of {list(ANSWER_HISTORIES)}, "
                             f"got {self.answer_history!r}")
        if self.answer_history == "hidden" and (self.prompt_mode != "dialogue" or self.actions_per_call != 1):
            raise ValueError("ProcessorConfig.answer_history='hidden' needs prompt_mode='dialogue' and actions_per_call=1 "
                             f"(got {self.prompt_mode!r}, k={self.actions_per_call}); use answer_history='shown'")
        if self.window_turns < 1:
            raise ValueError(f"ProcessorConfig.window_turns must be >= 1, got {self.window_turns}")
        if self.room_template and (self.prompt_mode != "dialogue" or self.room_template.count("{room}") != 1
                                   or not self.room_names):
            raise ValueError("ProcessorConfig.room_template needs prompt_mode='dialogue', one '{room}' in the template "
                             f"and the room_names (got {self.prompt_mode!r}, {self.room_template!r}, {self.room_names!r})")
        if self.room_source not in ROOM_HINT_FIELDS:
            raise ValueError(f"ProcessorConfig.room_source must be one of {list(ROOM_HINT_FIELDS)}, got {self.room_source!r}")
        if self.turn_style not in TURN_STYLES or (self.turn_style != "chat" and self.prompt_mode != "dialogue"):
            raise ValueError(f"ProcessorConfig.turn_style must be one of {list(TURN_STYLES)}, and 'compact' needs "
                             f"prompt_mode='dialogue' (got {self.turn_style!r}, {self.prompt_mode!r})")
        if self.step_template and self.step_template.count("{step}") != 1:
            raise ValueError(f"ProcessorConfig.step_template needs one '{{step}}', got {self.step_template!r}")
        if self.num_history < 0 or self.actions_per_call < 1:
            raise ValueError("ProcessorConfig: num_history must be >= 0 and actions_per_call >= 1")

    @property
    def window_frames(self) -> int:
        """Frames a dialogue window spans: `window_turns` turns, one every `actions_per_call` frames."""
        return self.window_turns * self.actions_per_call

    def _misalignment(self, aligned: tuple[int, int]) -> str:
        h, w = self.gfm_image_size
        gp, vp, m = self.gfm_patch_size, self.vlm_patch_size, self.merge_size
        gh, gw = self.vlm_grid
        options = []
        for grid_h, grid_w in {(2 * (h // gp // 2), 2 * (w // gp // 2)), (2 * -(-h // gp // 2), 2 * -(-w // gp // 2))}:
            if grid_h and grid_w:
                options.append(f"image_size={(grid_h * vp, grid_w * vp)} with gfm_image_size={(grid_h * gp, grid_w * gp)}")
        return (
            f"GFM input {h}x{w} (patch {gp}) gives a {h // gp}x{w // gp} patch grid, but the VLM image "
            f"{self.image_size[0]}x{self.image_size[1]} has a {gh}x{gw} pre-merge grid, so {m}x{m} groups would not "
            f"match merged image tokens. Use gfm_image_size={aligned} for this image_size, or, to keep the GFM "
            f"near {h}x{w}: " + "; ".join(sorted(options))
        )

    def aligned_gfm_size(self) -> tuple[int, int]:
        gh, gw = self.vlm_grid
        return (gh * self.gfm_patch_size, gw * self.gfm_patch_size)

    @property
    def vlm_grid(self) -> tuple[int, int]:
        """Pre-merge patch grid (grid_h, grid_w) of one image; the GFM patch grid equals it."""
        return (self.image_size[0] // self.vlm_patch_size, self.image_size[1] // self.vlm_patch_size)

    @property
    def tokens_per_image(self) -> int:
        gh, gw = self.vlm_grid
        return (gh // self.merge_size) * (gw // self.merge_size)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in data.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "ProcessorConfig") -> ProcessorConfig:
        return config_from_dict(cls, data, where)


@dataclass
class Prompt:
    """One tokenised prompt.

    - `input_ids: int64 [T]`; `image_mask: bool [T]` (True at `<|image_pad|>`).
    - `prefix_len`: tokens up to the end of the task text; they do not depend on the frames, so
      their KV can be computed once per episode.
    - `num_images`: images in order of appearance (history frames oldest first, then current).
    """

    input_ids: torch.Tensor
    image_mask: torch.Tensor
    prefix_len: int
    num_images: int

    def __len__(self) -> int:
        return int(self.input_ids.shape[0])


class DialogueTokens(NamedTuple):
    """`Processor.encode_dialogue`'s sequence: `ids`, `owner` (turn of each answer token, -1
    elsewhere) and `room_at` (position of each turn's room-name first token; [] without room hints)."""

    ids: list[int]
    owner: list[int]
    room_at: list[int]


class Processor:
    """Prompt building, image preprocessing and action encoding for one tokenizer."""

    def __init__(self, config: ProcessorConfig, tokenizer: TextTokenizer) -> None:
        self.config = config
        self.tokenizer = tokenizer
        self.image_token_id = tokenizer.token_id(IMAGE_PAD)
        self.vision_start_id = tokenizer.token_id(VISION_START)
        self.vision_end_id = tokenizer.token_id(VISION_END)
        self.im_end_id = tokenizer.token_id(IM_END)
        self._action_pieces = self._build_action_pieces()
        self.room_pieces = self._build_room_pieces()
        self.room_first_tokens = [piece[0] for piece in self.room_pieces]  # what a room is named by, class order

    # ------------------------------------------------------------------ actions
    @property
    def action_texts(self) -> tuple[str, ...]:
        """Surface form of each Habitat action id in the configured style."""
        return ACTION_STYLES[self.config.action_style]

    def _build_action_pieces(self) -> tuple[tuple[tuple[int, ...], ...], tuple[tuple[int, ...], ...]]:
        sep = _SEPARATOR[self.config.action_style]
        first = tuple(tuple(self.tokenizer.encode(t)) for t in self.action_texts)
        later = tuple(tuple(self.tokenizer.encode(sep + t)) for t in self.action_texts)
        for pieces in (first, later):
            for a, pa in enumerate(pieces):
                for b, pb in enumerate(pieces):
                    if a != b and pb[: len(pa)] == pa:
                        raise ValueError(
                            f"the tokenizer encodes action {self.action_texts[a]!r} as a prefix of "
                            f"{self.action_texts[b]!r} ({pa} vs {pb}); actions must be prefix-free to be scored"
                        )
        if self.config.answer_history == "hidden" and any(len(p) != 1 for p in first):
            raise ValueError(f"hidden answers feed nothing of the chosen action back, so each action must be one token; "
                             f"this tokenizer gives {first}: use answer_history='shown'")
        return first, later

    def _build_room_pieces(self) -> tuple[tuple[int, ...], ...]:
        """Token ids of each room name as the room hint writes it (" " + name); first tokens distinct."""
        if not self.config.room_template:
            return ()
        pieces = tuple(tuple(self.tokenizer.encode(" " + name)) for name in self.config.room_names)
        firsts = [p[0] for p in pieces]
        if len(set(firsts)) != len(firsts):
            raise ValueError(f"room names {self.config.room_names} share a first token under this tokenizer ({firsts}); "
                             "the room hint is read from its first token: build the tokenizer with the names in its corpus")
        return pieces

    @property
    def room_hints(self) -> bool:
        """Whether each turn's query names a room (`room_template`; which one: `room_source`)."""
        return bool(self.config.room_template)

    def action_pieces(self, position: int) -> tuple[tuple[int, ...], ...]:
        """Token ids of each action (index = Habitat id) as the `position`-th action of an answer."""
        return self._action_pieces[0 if position == 0 else 1]

    def encode_actions(self, actions: list[int]) -> list[int]:
        """Answer tokens for `actions` (k of them), ending with `<|im_end|>`."""
        if not actions:
            raise ValueError("encode_actions: need at least one action")
        ids: list[int] = []
        for i, action in enumerate(actions):
            if action not in (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT):
                raise ValueError(f"encode_actions: {action!r} is not a Habitat action id (0..3)")
            ids.extend(self.action_pieces(i)[action])
        ids.append(self.im_end_id)
        return ids

    def shown_answer(self, actions: list[int]) -> list[int]:
        """The tokens a turn's answer leaves in the sequence: `encode_actions(actions)`, or with
        `answer_history="hidden"` `<|im_end|>` alone, whatever the actions."""
        answer = self.encode_actions(list(actions))
        return [self.im_end_id] if self.config.answer_history == "hidden" else answer

    def answer_targets(self, labels: list[int], shown: list[int]) -> list[int]:
        """Training targets of one answer whose tokens are `shown_answer(shown)`, supervised with
        `labels` (both k actions): the answer's own tokens where they agree; where they differ
        (DAgger: the learner executed `shown`, the teacher labels `labels`), or where the answer
        is hidden, only the first token is supervised, with the label's first token (the decision
        `decoding="scores"` reads), and the rest are -100. Same length as `shown_answer(shown)`."""
        if self.config.answer_history == "hidden":
            return [self.action_pieces(0)[labels[0]][0]]
        answer = self.encode_actions(list(shown))
        if list(labels) == list(shown):
            return answer
        if len(labels) != len(shown):
            raise ValueError(f"answer_targets: {len(labels)} labels for an answer of {len(shown)} actions")
        return [self.action_pieces(0)[labels[0]][0]] + [-100] * (len(answer) - 1)

    def actions_text(self, actions: list[int]) -> str:
        return _SEPARATOR[self.config.action_style].join(self.action_texts[a] for a in actions)

    def parse(self, text: str) -> list[int]:
        return parse_actions(text, self.config.actions_per_call)

    # ------------------------------------------------------------------ prompt
    def _image_ids(self) -> list[int]:
        return [self.vision_start_id, *[self.image_token_id] * self.config.tokens_per_image, self.vision_end_id]

    def _with_images(self, template: str, key: str, count: int) -> list[int]:
        before, after = template.split("{" + key + "}")
        ids = self.tokenizer.encode(before)
        for i in range(count):
            if i:
                ids += self.tokenizer.encode(" ")
            ids += self._image_ids()
        return ids + self.tokenizer.encode(after)

    def encode_prompt(self, instruction: str, num_history: int, step: int | None = None) -> Prompt:
        """Prompt for `num_history` history frames plus the current frame (= a window's prefix
        with `num_history` memory frames followed by its first turn's query); `step`, the current
        frame's index, is what step hints write and nothing else takes."""
        head = self.window_prefix(instruction, 0)
        ids = self.window_prefix(instruction, num_history) + self.turn_query(first=True, step=step)
        input_ids = torch.tensor(ids, dtype=torch.long)
        return Prompt(input_ids, input_ids == self.image_token_id, len(head), num_history + 1)

    def window_prefix(self, instruction: str, num_memory: int) -> list[int]:
        """Token ids of system + task text, then `num_memory` frames with the history template."""
        instruction = instruction.strip()
        if not instruction:
            raise ValueError("encode_prompt: the instruction is empty")
        c = self.config
        head = (
            f"{IM_START}system\n{c.system_prompt}{IM_END}\n{IM_START}user\n"
            + c.task_template.format(instruction=instruction, actions=c.action_help[c.action_style])
        )
        ids = self.tokenizer.encode(head)
        if num_memory:
            ids += self._with_images(c.history_template, "images", num_memory)
        return ids

    def turn_query_parts(self, first: bool, step: int | None = None) -> tuple[list[int], list[int]]:
        """The token ids of one turn's query before and after its room name: (a new user message
        unless `first`) the current frame (and, with room hints, the hint's text up to the name),
        then (the hint's rest, the step hint of frame `step` and) the assistant header. Without
        room hints the second part holds the step hint and the header alone. A "compact"
        `turn_style` writes neither header. Step hints need `step`; nothing else takes it."""
        chat = self.config.turn_style == "chat"
        ids = [] if first or not chat else self.tokenizer.encode(f"\n{IM_START}user\n")
        ids += self._with_images(self.config.current_template, "image", 1)
        tail = self.step_hint_ids(step)
        tail += self.tokenizer.encode(f"{IM_END}\n{IM_START}assistant\n") if chat else []
        if not self.room_hints:
            return ids, tail
        before, after = self.config.room_template.split("{room}")
        return ids + self.tokenizer.encode(before), self.tokenizer.encode(after) + tail

    @property
    def step_hints(self) -> bool:
        """Whether each turn's query says the index of its frame (`step_template`)."""
        return bool(self.config.step_template)

    def step_hint_ids(self, step: int | None) -> list[int]:
        """The tokens a step hint writes for frame `step` ([] without step hints)."""
        if not self.step_hints:
            if step is not None:
                raise ValueError("a step was given but this processor writes no step hints (step_template is empty)")
            return []
        if step is None or int(step) < 0:
            raise ValueError(f"step hints need each turn's frame index (>= 0), got {step!r}")
        return self.tokenizer.encode(self.config.step_template.format(step=int(step)))

    def turn_query(self, first: bool, room: int | None = None, step: int | None = None) -> list[int]:
        """Token ids of one turn up to the answer (`turn_query_parts` joined by room `room`'s name,
        a `room_names` index, which room hints need and nothing else takes; `step` as there)."""
        before, after = self.turn_query_parts(first, step)
        return before + self.room_name_ids(room) + after

    def room_name_ids(self, room: int | None) -> list[int]:
        """The tokens a room hint writes for room class `room` ([] without room hints)."""
        if not self.room_hints:
            if room is not None:
                raise ValueError("a room was given but this processor writes no room hints (room_template is empty)")
            return []
        if room is None or not 0 <= int(room) < len(self.room_pieces):
            raise ValueError(f"room hints need each turn's room, a class 0..{len(self.room_pieces) - 1} of "
                             f"{self.config.room_names}; got {room!r}")
        return list(self.room_pieces[int(room)])

    def encode_dialogue(self, instruction: str, num_memory: int, turns: list[list[int]],
                        rooms: list[int] | None = None, start_step: int | None = None) -> DialogueTokens:
        """A training sequence: the window prefix, then per turn its query and answer (`turns[i]`:
        that turn's k actions; `rooms[i]`: its room class, room hints only; `start_step`: the
        first turn's frame index, step hints only; turn i shows frame `start_step + i·k`).
        Returns its ids, the turn index of each answer token (-1 outside answers) and, with room
        hints, the position of each turn's room-name first token. One turn is the per-step sample."""
        if not turns:
            raise ValueError("encode_dialogue: a window needs at least one turn")
        if self.room_hints and (rooms is None or len(rooms) != len(turns)):
            raise ValueError(f"encode_dialogue: room hints need one room per turn ({len(turns)} turns, rooms {rooms!r})")
        if self.step_hints and start_step is None:
            raise ValueError("encode_dialogue: step hints need the window's start_step (the first turn's frame index)")
        ids = self.window_prefix(instruction, num_memory)
        owner = [-1] * len(ids)
        room_at: list[int] = []
        for i, actions in enumerate(turns):
            step = start_step + i * self.config.actions_per_call if self.step_hints else None
            before, after = self.turn_query_parts(first=i == 0, step=step)
            name = self.room_name_ids(rooms[i] if self.room_hints else None)
            if name:
                room_at.append(len(ids) + len(before))
            query = before + name + after
            answer = self.shown_answer(list(actions))
            ids += query + answer
            owner += [-1] * len(query) + [i] * len(answer)
        return DialogueTokens(ids, owner, room_at)

    def segment_token_ids(self, text: str) -> list[int]:
        """Tokens of an instruction segment, for its embedding (retention, paper §III-C)."""
        return self.tokenizer.encode(text.strip())

    # ------------------------------------------------------------------ images
    @staticmethod
    def _to_float_image(rgb) -> torch.Tensor:
        if isinstance(rgb, np.ndarray):
            rgb = torch.from_numpy(np.ascontiguousarray(rgb))
        if not isinstance(rgb, torch.Tensor) or rgb.dim() != 3 or rgb.shape[-1] != 3 or rgb.dtype != torch.uint8:
            shape = tuple(rgb.shape) if hasattr(rgb, "shape") else type(rgb).__name__
            raise ValueError(f"expected an RGB image uint8 [H, W, 3], got {shape} {getattr(rgb, 'dtype', '')}")
        return rgb_to_float(rgb)

    def preprocess(self, rgb) -> tuple[torch.Tensor, torch.Tensor]:
        """`rgb: uint8 [H, W, 3]` → (GFM frame `float [3, Hg, Wg] in [0, 1]`, VLM patches
        `float [grid_h * grid_w, 3 · temporal · p · p]` in Qwen's merge order, normalised)."""
        image = self._to_float_image(rgb)
        gfm = resize_frames(image, self.config.gfm_image_size)
        vlm = resize_frames(image, self.config.image_size)
        return gfm, self.patchify(vlm)

    def patchify(self, image: torch.Tensor) -> torch.Tensor:
        """`image: float [3, H, W] in [0, 1]` at `image_size` → `[grid_h * grid_w, 3 · T · p · p]`.

        Patches are ordered merge unit by merge unit (units row-major, the 2×2 patches of a unit
        row-major), each patch repeated `temporal_patch_size` times, as Qwen's vision tower expects.
        """
        c = self.config
        if tuple(image.shape) != (3, *c.image_size):
            raise ValueError(f"patchify: expected [3, {c.image_size[0]}, {c.image_size[1]}], got {tuple(image.shape)}")
        mean = torch.tensor(c.image_mean).view(3, 1, 1)
        std = torch.tensor(c.image_std).view(3, 1, 1)
        x = (image - mean) / std
        p, m = c.vlm_patch_size, c.merge_size
        gh, gw = c.vlm_grid
        x = x.reshape(3, gh // m, m, p, gw // m, m, p).permute(1, 4, 2, 5, 0, 3, 6)  # [gh/m, gw/m, m, m, 3, p, p]
        x = x.unsqueeze(5).expand(-1, -1, -1, -1, -1, c.temporal_patch_size, -1, -1)
        return x.reshape(gh * gw, 3 * c.temporal_patch_size * p * p).contiguous()

    def image_grid_thw(self, num_images: int) -> torch.Tensor:
        gh, gw = self.config.vlm_grid
        return torch.tensor([[1, gh, gw]] * num_images, dtype=torch.long)

    # ------------------------------------------------------------------ io
    def save_pretrained(self, folder: str | Path) -> None:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / PROCESSOR_CONFIG).write_text(json.dumps(self.config.to_dict(), indent=2, ensure_ascii=False) + "\n")
        self.tokenizer.save(folder)

    @classmethod
    def from_pretrained(cls, folder: str | Path) -> Processor:
        folder = Path(folder)
        path = folder / PROCESSOR_CONFIG
        if not path.is_file():
            raise CheckpointNotFound(f"{path} not found; a policy checkpoint holds its processor_config.json")
        data = read_json(path, "the ProcessorConfig JSON object", CheckpointError)
        return cls(ProcessorConfig.from_dict(data, str(path)), load_tokenizer(folder))


def window_start(step: int, window_frames: int) -> int:
    """The first frame of the dialogue window that frame `step` belongs to (windows of
    `window_frames` frames, `ProcessorConfig.window_frames`)."""
    return step - step % window_frames


def sample_history(step: int, num_history: int) -> list[int]:
    """Frame indices of the history shown at step `step` (frames 0..step-1 exist before it).

    All earlier frames while there are at most `num_history`; otherwise `num_history` indices
    spread uniformly over [0, step - 1] (both ends included), ascending and distinct.
    """
    if step <= num_history:
        return list(range(step))
    if num_history == 0:
        return []
    if num_history == 1:
        return [0]
    return [round(i * (step - 1) / (num_history - 1)) for i in range(num_history)]
