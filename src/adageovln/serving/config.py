"""The server's settings (a dataclass; JSON with strict loading, like every config here)."""

from __future__ import annotations

import dataclasses
import ipaddress
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adageovln.config import config_from_dict, load_config
from adageovln.errors import ConfigError


@dataclass
class ServerConfig:
    """How `adageovln serve` listens and what it accepts.

    - `host`, `port`: where to listen (port 0 = any free port). A host that is not a loopback
      address requires `api_key`.
    - `api_key`: when set, every WebSocket handshake must carry it in the `X-API-Key` header
      (or `Authorization: Bearer <key>`); `GET /healthz` stays open.
    - `max_message_bytes`: the largest WebSocket message; a bigger one closes that connection
      (code 1009) and nothing else.
    - `max_image_pixels`: the largest image (H·W), checked before decoding.
    - `max_sessions`: concurrent connections; the next one gets a `too_many_sessions` error.
    - `idle_timeout_s`: a session with no message for this long gets `idle_timeout` and is closed.
    - `reset_timeout_s`: the same, sooner, for a connection with no episode going (before its
      first successful `reset`, or after a failed step): such a connection holds a session slot
      without using it, so it cannot keep every slot for the idle timeout.
    - `max_episode_steps`: steps per episode before `episode_limit` (the KV memory of `full`
      retention grows with every step).
    - `max_instruction_chars`: the longest instruction.
    - `retention`, `retention_kwargs`, `reuse_history`, `decoding`: passed to each session's Agent.
    - `stop_threshold`, `stop_after_forward`: the Agent's STOP decision rules (`adageovln.policy.
      Agent`; None and 0: the argmax, the default), as `adageovln eval --stop-threshold /
      --stop-after-forward` measured them. `route_distance_model` (a JSON file of `adageovln
      fit-route-distance`; None: off) and `route_distance_factor`: the Agent's `route_distance`
      rule (STOP once its odometry reaches the factor × the distance predicted from the
      instruction), as `eval --stop-at-route-distance` measured it. `goal_room_words` (a JSON file
      of `adageovln goal-room-words`; None: off), `goal_room_calls`, `goal_room_threshold`,
      `goal_room_after`: the Agent's `goal_room` rule (STOP once the policy's `here` head has named
      the goal's room type at the last calls), as `eval --stop-in-goal-room`. `goal_detector` (a
      folder of `adageovln train-goal-detector`; None: off), `goal_detector_threshold`,
      `goal_detector_calls`, `goal_detector_room`: the Agent's `goal_detector` rule (STOP once the detector has seen the
      instruction's stop landmark at the last calls), as `eval --stop-at-goal-detector`. `turn_when_blocked`: after a
      MOVE_FORWARD that did not move, the next call may not answer MOVE_FORWARD first, as `eval
      --turn-when-blocked`. Both read the robot's measured positions where its frames carry
      `pose.position` (every frame of an episode). Without them the odometry is dead reckoning
      of the answers, and a blocked move is a frame equal to the one before, which a simulator
      renders and a real camera never does: a forward answer then counts as a full step.
    - `torch_threads`: CPU threads of each inference worker (None: torch's default).
    - `workers`: inference worker threads, i.e. how many sessions step at the same time. 1 suits a
      CPU (one step already uses every intra-op thread); a GPU deployment may overlap sessions with
      more (the policy is safe to step from several threads: fusion injection is per thread).
    """

    host: str = "127.0.0.1"
    port: int = 8765
    api_key: str | None = None
    max_message_bytes: int = 8 * 2**20
    max_image_pixels: int = 1920 * 1200
    max_sessions: int = 8
    idle_timeout_s: float = 300.0
    reset_timeout_s: float = 10.0
    max_episode_steps: int = 2000
    max_instruction_chars: int = 4000
    retention: str = "full"
    retention_kwargs: dict = field(default_factory=dict)
    reuse_history: bool = True
    decoding: str = "scores"
    stop_threshold: float | None = None
    stop_after_forward: int = 0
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
    turn_when_blocked: bool = False
    torch_threads: int | None = None
    workers: int = 1

    def __post_init__(self) -> None:
        for name in ("max_message_bytes", "max_image_pixels", "max_sessions", "max_episode_steps",
                     "max_instruction_chars", "workers"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"ServerConfig.{name} must be positive, got {getattr(self, name)}")
        if self.torch_threads is not None and self.torch_threads <= 0:
            raise ValueError(f"ServerConfig.torch_threads must be positive or None, got {self.torch_threads}")
        for name in ("idle_timeout_s", "reset_timeout_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ServerConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0 <= int(self.port) < 65536:
            raise ValueError(f"ServerConfig.port must be in 0..65535, got {self.port}")
        if self.api_key is not None and not self.api_key:
            raise ValueError("ServerConfig.api_key must be None or a non-empty string")
        if not is_loopback(self.host) and self.api_key is None:
            raise ValueError(
                f"binding {self.host!r} exposes the server beyond this machine: set an API key "
                "(--api-key or the ADAGEOVLN_API_KEY environment variable), or bind 127.0.0.1"
            )

    def to_dict(self, redact: bool = True) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        if redact and data["api_key"] is not None:
            data["api_key"] = "***"
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "ServerConfig") -> ServerConfig:
        """Strict and typed (`adageovln.config.config_from_dict`)."""
        return config_from_dict(cls, data, where)

    @classmethod
    def load(cls, path: str | Path) -> ServerConfig:
        return load_config(cls, path)


def server_config(path: str | Path | None, flags: dict[str, Any]) -> ServerConfig:
    """The server's config: the fields of the JSON file at `path` (when given), overridden by the
    `flags` that are not None; the API key is the flag's, else `$ADAGEOVLN_API_KEY`, else the file's."""
    import os

    from adageovln.config import read_json

    fields = read_json(path, "a JSON object of ServerConfig fields") if path else {}
    if not isinstance(fields, dict):
        raise ConfigError(f"{path}: expected a JSON object of ServerConfig fields, got a {type(fields).__name__}")
    flags = {**flags, "api_key": flags.get("api_key") or os.environ.get("ADAGEOVLN_API_KEY") or fields.get("api_key")}
    fields.update({k: v for k, v in flags.items() if v is not None})
    return ServerConfig.from_dict(fields, str(path) if path else "serve flags")


def check_port_free(host: str, port: int) -> None:
    """A ConfigError naming the address unless `host:port` can be bound now (port 0 always can)."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ConfigError(f"--host {host!r} cannot be resolved ({exc}); pass an address of this machine") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            raise ConfigError(f"cannot listen on {host}:{port} ({exc.strerror}); another process holds the port: "
                              "stop it or pass another --port") from None


def is_loopback(host: str) -> bool:
    """True for `localhost` and loopback IP addresses (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
