"""One connection's episode state and the validation of its messages.

A Session owns one `Agent` (its GeometryStream KV memory, feature buffer, image/Δ caches and
VLM prefix cache); all Agents share the loaded policy weights, which inference never writes.
The Agent is created lazily on the first `reset` and touched only by the inference worker.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from adageovln_client.protocol import ProtocolError

from adageovln.policy.odometry import measured_point
from adageovln.serving.config import ServerConfig

INTRINSIC_KEYS = ("width", "height", "fx", "fy", "cx", "cy")


@dataclass
class ResetRequest:
    instruction: str
    episode_id: str | None
    intrinsics: dict | None


@dataclass
class StepRequest:
    """`pose` is validated and kept for the robot's own logs; the model reads no pose (the GFM
    estimates its camera from the frames). Its `position` ([x, y, z] metres in any fixed frame),
    sent with every frame of an episode, is the agent's odometry (`Agent.act(..., position=)`: the
    route-distance STOP and the blocked test of turn-when-blocked read it)."""

    image: object  # the undecoded `image` field
    timestamp: float | None
    pose: dict | None

    @property
    def position(self) -> list[float] | None:
        """The pose's position, or None where the frame came without one."""
        return None if self.pose is None else self.pose.get("position")


@dataclass
class Session:
    """Per-connection state. `image_hw` is the frame size of the current episode: the size
    declared by the reset's intrinsics, else that of the episode's first frame."""

    session_id: str
    agent_factory: Callable[[], object]
    agent: object | None = None
    instruction: str | None = None
    episode_id: str | None = None
    intrinsics: dict | None = None
    image_hw: tuple[int, int] | None = None
    steps: int = 0
    with_positions: bool | None = None  # whether this episode's frames carry `pose.position` (its first says)

    def reset(self, request: ResetRequest) -> None:
        """Runs on the inference worker: new episode, every per-episode state cleared."""
        if self.agent is None:
            self.agent = self.agent_factory()
        self.instruction = None  # stays None if Agent.reset raises
        info = {"episode_id": request.episode_id, "intrinsics": request.intrinsics}
        self.agent.reset(request.instruction, info)
        self.instruction = request.instruction
        self.episode_id = request.episode_id
        self.intrinsics = request.intrinsics
        self.image_hw = (request.intrinsics["height"], request.intrinsics["width"]) if request.intrinsics else None
        self.steps = 0
        self.with_positions = None

    def check_frame(self, rgb: np.ndarray) -> None:
        """The frame must keep the episode's size (the GFM's memory holds frames of one camera)."""
        hw = (int(rgb.shape[0]), int(rgb.shape[1]))
        if self.image_hw is None:
            self.image_hw = hw
        elif hw != self.image_hw:
            source = "declared by the reset's intrinsics" if self.intrinsics else "of this episode's first frame"
            raise ProtocolError(
                "image_size",
                f"image is {hw[0]}x{hw[1]} but the episode's frames are {self.image_hw[0]}x{self.image_hw[1]} "
                f"({source}); send every frame at one size, or reset with new intrinsics",
            )

    def check_position(self, position: list[float] | None) -> None:
        """Every frame of an episode carries `pose.position`, or none does (the first frame says):
        the agent's odometry reads either the positions or its own actions, not a mix."""
        given = position is not None
        if self.with_positions is None:
            self.with_positions = given
        elif given != self.with_positions:
            first = "carried" if self.with_positions else "did not carry"
            raise ProtocolError("bad_field", f'this frame {"carries" if given else "lacks"} "pose.position" but the '
                                f"episode's first frame {first} one; send it with every frame of an episode or with "
                                "none (reset to change)")

    def check_turn(self, request: str) -> None:
        """A `step` must come at a call's frame of a dialogue policy answering k > 1 actions per
        call, an `observe` between two calls (after each of a chunk's first k - 1 actions); a
        per-step policy also takes steps without the frames between (its history then holds
        only the call frames)."""
        config = self.agent.processor.config
        k, frame, between = config.actions_per_call, self.agent.step, self.agent.between_calls
        if request == "observe" and not between:
            raise ProtocolError("out_of_turn", f'"observe" at frame {frame}, which is a call\'s: send it as a "step" '
                                f"(with {k} action(s) per call, observe only the frames after each chunk's first "
                                f"{k - 1} actions)")
        if request == "step" and between and config.prompt_mode == "dialogue":
            raise ProtocolError("out_of_turn", f'"step" at frame {frame}, between two calls: this policy answers {k} '
                                f'actions per call and streams every frame; send the frames after each of a chunk\'s '
                                f'first {k - 1} actions as "observe" (metadata observe_between)')

    def observe(self, rgb: np.ndarray, position: list[float] | None = None) -> dict:
        """Runs on the inference worker: one frame between calls streamed (`Agent.observe`), with
        its measured position or None."""
        gfm_s, retention_s, kv_bytes = self.agent.observe(rgb, position)
        return {"step": int(self.agent.step - 1), "kv_bytes": int(kv_bytes), "gfm_s": gfm_s, "retention_s": retention_s}

    def act(self, rgb: np.ndarray, position: list[float] | None = None) -> dict:
        """Runs on the inference worker: one Agent step (the frame and its measured position, or
        None) → the fields of the `actions` answer."""
        actions = self.agent.act(rgb, position=position)
        stats = self.agent.last_stats
        self.steps += 1
        return {
            "actions": [int(a) for a in actions],
            "step": int(stats.step),
            "gfm_s": float(stats.latency_gfm_s),
            "retention_s": float(stats.latency_retention_s),
            "vlm_s": float(stats.latency_vlm_s),
            "kv_bytes": int(stats.kv_bytes),
            "prompt_tokens": int(stats.prompt_tokens),
            "action_logits": self.agent.decisions[-1].first_logits.detach().float().cpu().numpy(),
        }


def _field(message: dict, name: str, types: tuple, required: bool, what: str):
    if name not in message or message[name] is None:
        if required:
            raise ProtocolError("missing_field", f'"{message["type"]}" needs the field "{name}" ({what})')
        return None
    value = message[name]
    if not isinstance(value, types) or isinstance(value, bool) and bool not in types:
        raise ProtocolError(
            "bad_field", f'"{message["type"]}.{name}" must be {what}, got {type(value).__name__}'
        )
    return value


def parse_reset(message: dict, config: ServerConfig) -> ResetRequest:
    instruction = _field(message, "instruction", (str,), True, "a non-empty string")
    if not instruction.strip():
        raise ProtocolError("bad_field", '"reset.instruction" is empty; send the navigation instruction text')
    if len(instruction) > config.max_instruction_chars:
        raise ProtocolError(
            "bad_field",
            f'"reset.instruction" has {len(instruction)} characters, more than {config.max_instruction_chars}',
        )
    episode_id = _field(message, "episode_id", (str, int), False, "a string")
    intrinsics = _field(message, "intrinsics", (dict,), False, f"a map with {', '.join(INTRINSIC_KEYS)}")
    if intrinsics is not None:
        intrinsics = _parse_intrinsics(intrinsics, config)
    return ResetRequest(instruction, None if episode_id is None else str(episode_id), intrinsics)


def _parse_intrinsics(value: dict, config: ServerConfig) -> dict:
    missing = [k for k in INTRINSIC_KEYS if k not in value]
    if missing:
        raise ProtocolError("missing_field", f'"reset.intrinsics" lacks {missing}; give {list(INTRINSIC_KEYS)}')
    out = {}
    for key in INTRINSIC_KEYS:
        v = value[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ProtocolError("bad_field", f'"reset.intrinsics.{key}" must be a finite number, got {v!r}')
        out[key] = v
    for key in ("width", "height"):
        if not float(out[key]).is_integer() or out[key] <= 0:
            raise ProtocolError("bad_field", f'"reset.intrinsics.{key}" must be a positive integer, got {out[key]!r}')
        out[key] = int(out[key])
    if out["width"] * out["height"] > config.max_image_pixels:
        raise ProtocolError(
            "image_size",
            f"intrinsics declare {out['height']}x{out['width']} frames, more than the server's "
            f"{config.max_image_pixels} pixels; resize on the robot and scale fx, fy, cx, cy with it",
        )
    return out


def parse_step(message: dict) -> StepRequest:
    image = message.get("image")
    if image is None:
        raise ProtocolError("missing_field", '"step" needs the field "image" (uint8 [H, W, 3] or {"format", "data"})')
    timestamp = _field(message, "timestamp", (int, float), False, "a number (seconds)")
    pose = _field(message, "pose", (dict,), False, 'a map such as {"position": [x, y, z], "rotation": [x, y, z, w]}')
    if pose is not None and pose.get("position") is not None:
        try:
            measured_point(pose["position"])
        except ValueError as exc:
            raise ProtocolError("bad_field", f'"{message["type"]}.pose.position": {exc}') from None
    return StepRequest(image, None if timestamp is None else float(timestamp), pose)
