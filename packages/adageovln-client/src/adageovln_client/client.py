"""A blocking client for the adageovln policy server, for robot code (no asyncio needed).

    from adageovln_client import PolicyClient

    with PolicyClient.connect("ws://10.0.0.2:8765", api_key="...") as client:
        print(client.metadata["image_size"])          # what the model looks at, (H, W)
        client.reset("walk past the sofa and stop at the door")
        while True:
            result = client.step(camera.read())       # uint8 [H, W, 3]
            for action in result.actions: ...          # 0 STOP, 1 FORWARD 0.25 m, 2/3 TURN 15°

`step_async` sends a frame on a background thread and returns a Future, so the robot can keep
executing the previous actions meanwhile (see `adageovln_client.loop`).
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from websockets.exceptions import InvalidStatus, WebSocketException
from websockets.sync.client import ClientConnection, connect

from adageovln_client.images import encode_image
from adageovln_client.protocol import PROTOCOL_VERSION, pack, unpack

API_KEY_HEADER = "X-API-Key"


class ServerError(RuntimeError):
    """The server answered with an `error` message; `code` is one of protocol.ERROR_CODES."""

    def __init__(self, code: str, message: str, request: str | None = None) -> None:
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.request = request


@dataclass
class StepResult:
    """One `actions` answer: the k actions of this step and what it cost.

    `latency`: seconds, keys `decode_s`, `queue_s`, `gfm_s`, `retention_s`, `vlm_s`, `server_s`
    (all server-side) plus `round_trip_s` measured here around the request.
    """

    actions: list[int]
    step: int
    latency: dict[str, float]
    kv_bytes: int
    prompt_tokens: int
    action_logits: np.ndarray
    timestamp: float | None = None
    raw: dict = field(default_factory=dict, repr=False)


class PolicyClient:
    """One session on the server (one episode at a time). Not thread-safe except `step_async`
    and `observe_async`, which serialise their requests on one background thread."""

    def __init__(self, connection: ClientConnection, metadata: dict, timeout: float = 10.0) -> None:
        self._ws = connection
        self.metadata = metadata
        self.timeout = timeout
        self._executor: ThreadPoolExecutor | None = None

    @classmethod
    def connect(
        cls,
        url: str,
        api_key: str | None = None,
        *,
        timeout: float = 10.0,
        retries: int = 3,
        retry_delay: float = 0.5,
        max_message_bytes: int = 16 * 2**20,
    ) -> PolicyClient:
        """Open a session: connect (with `retries` more attempts, `retry_delay` doubling each
        time) and read the server's metadata message. An API-key rejection is not retried; a
        server that refuses the session answers an error instead of metadata, raised as
        `ServerError` with its code (`too_many_sessions` when it is full)."""
        headers = {API_KEY_HEADER: api_key} if api_key else {}
        delay = retry_delay
        for attempt in range(retries + 1):
            try:
                ws = connect(
                    url,
                    additional_headers=headers,
                    open_timeout=timeout,
                    close_timeout=timeout,
                    max_size=max_message_bytes,
                    compression=None,
                )
                break
            except InvalidStatus as exc:
                status = exc.response.status_code
                if status in (401, 403):
                    raise PermissionError(f"{url} refused the API key (HTTP {status}); pass api_key=...") from None
                if attempt == retries:
                    raise ConnectionError(f"{url} answered HTTP {status}") from exc
            except (OSError, TimeoutError, WebSocketException) as exc:
                if attempt == retries:
                    raise ConnectionError(f"cannot connect to {url} after {retries + 1} attempts: {exc}") from exc
            time.sleep(delay)
            delay *= 2
        metadata = _receive(ws, timeout)
        if metadata.get("type") == "error":  # e.g. too_many_sessions: the server refused this connection
            ws.close()
            raise ServerError(str(metadata.get("code")), str(metadata.get("message")))
        if metadata.get("type") != "metadata":
            ws.close()
            raise ConnectionError(f"{url} did not send metadata first (got {metadata.get('type')!r})")
        if metadata.get("protocol_version") != PROTOCOL_VERSION:
            ws.close()
            raise ConnectionError(
                f"server speaks protocol {metadata.get('protocol_version')}, this client {PROTOCOL_VERSION}; "
                "install the client version that matches the server"
            )
        return cls(ws, metadata, timeout)

    # ------------------------------------------------------------------ requests
    def request(self, message: dict, timeout: float | None = None) -> dict:
        """Send one message and return the answer; an `error` answer raises ServerError."""
        self._ws.send(pack(message))
        answer = _receive(self._ws, timeout if timeout is not None else self.timeout)
        if answer.get("type") == "error":
            raise ServerError(str(answer.get("code")), str(answer.get("message")), answer.get("request"))
        return answer

    def reset(self, instruction: str, episode_id: str | None = None, intrinsics: dict | None = None) -> dict:
        """Start an episode. `intrinsics`: optional camera `{"width", "height", "fx", "fy", "cx",
        "cy"}`; when given, every frame must be `height x width`. Returns the `reset_ok` message."""
        message = {"type": "reset", "instruction": instruction}
        if episode_id is not None:
            message["episode_id"] = str(episode_id)
        if intrinsics is not None:
            message["intrinsics"] = dict(intrinsics)
        return self.request(message)

    def step(
        self,
        image,
        *,
        image_format: str = "png",
        timestamp: float | None = None,
        pose: dict | None = None,
        timeout: float | None = None,
    ) -> StepResult:
        """Send a frame (`uint8 [H, W, 3]`, or an already encoded image) and get the actions.
        `pose`: optional odometry, e.g. `{"position": [x, y, z], "rotation": [x, y, z, w]}`; a
        `position` (metres, any fixed frame) sent with every frame of an episode is what the
        server's route-distance STOP and turn-when-blocked rules measure progress and blocked
        moves by (else they count the answers)."""
        start = time.perf_counter()
        answer = self.request(_frame_message("step", image, image_format, timestamp, pose), timeout)
        latency = {k: float(v) for k, v in dict(answer.get("latency", {})).items()}
        latency["round_trip_s"] = time.perf_counter() - start
        return StepResult(
            actions=[int(a) for a in answer["actions"]],
            step=int(answer["step"]),
            latency=latency,
            kv_bytes=int(answer.get("kv_bytes", 0)),
            prompt_tokens=int(answer.get("prompt_tokens", 0)),
            action_logits=np.asarray(answer.get("action_logits", np.zeros(0, np.float32))),
            timestamp=answer.get("timestamp"),
            raw=answer,
        )

    def observe(self, image, *, image_format: str = "png", timestamp: float | None = None,
                pose: dict | None = None, timeout: float | None = None) -> dict:
        """Send a frame seen between two calls (after each of a chunk's first k - 1 actions, when
        the metadata's `observe_between` is true); the model streams it and answers no action.
        Returns the `observed` message (`step`: the frame's index in the episode, `latency`)."""
        return self.request(_frame_message("observe", image, image_format, timestamp, pose), timeout)

    def step_async(self, image, **kwargs) -> Future:
        """`step` on a background thread; returns a Future of the StepResult."""
        return self._background(self.step, image, **kwargs)

    def observe_async(self, image, **kwargs) -> Future:
        """`observe` on the same background thread as `step_async` (so the two keep their order);
        returns a Future of the `observed` message."""
        return self._background(self.observe, image, **kwargs)

    def _background(self, fn, *args, **kwargs) -> Future:
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="adageovln-client")
        return self._executor.submit(fn, *args, **kwargs)

    def close(self) -> None:
        """End the session politely (`close` message), then the connection."""
        try:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
                self._executor = None
            self.request({"type": "close"})
        except (WebSocketException, OSError, TimeoutError, ServerError):
            pass
        finally:
            self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _frame_message(kind: str, image, image_format: str, timestamp: float | None, pose: dict | None) -> dict:
    """A `step` or `observe` message: the frame (`uint8 [H, W, 3]` encoded as `image_format`, or
    already encoded) and the optional timestamp and pose."""
    encoded = encode_image(image, image_format) if isinstance(image, np.ndarray) else image
    message = {"type": kind, "image": encoded}
    if timestamp is not None:
        message["timestamp"] = float(timestamp)
    if pose is not None:
        message["pose"] = pose
    return message


def _receive(ws: ClientConnection, timeout: float) -> dict:
    data = ws.recv(timeout=timeout)
    return unpack(data)
