"""The wire format shared by the policy server and this client: msgpack maps, arrays as typed binary.

Every message is one binary WebSocket frame holding one msgpack map with a string `"type"`.
A numpy array travels as the map `{"__ndarray__": True, "dtype": "<u1", "shape": [H, W, 3],
"data": <bytes>}` (C order, little-endian dtype string from a fixed allow-list); nothing is
ever pickled, and decoding an array never executes code or allocates more than its bytes.

Server → client:
- `metadata` (first message of every connection): `server_version`, `protocol_version`,
  `session_id`, `model`, `action_space`, `actions_per_call`, `observe_between`, `image_size`,
  `limits`, ... `observe_between` true: the model answers k > 1 actions per call and streams
  every frame, so the client sends the frame after each of a chunk's first k - 1 actions as an
  `observe` before the next `step` (a dialogue policy refuses a `step` without them).
- `reset_ok`: `episode_id`, `step` (0).
- `actions`: `actions` (list of action ids, k per call), `step`, `latency` (seconds: `decode_s`,
  `queue_s`, `gfm_s`, `retention_s`, `vlm_s`, `server_s`), `kv_bytes`, `prompt_tokens`,
  `action_logits` (float32 [4]), `timestamp` (echoed).
- `observed`: `step` (the frame's index in the episode), `kv_bytes`, `latency` (`decode_s`, `queue_s`,
  `gfm_s`, `retention_s`, `server_s`), `timestamp` (echoed).
- `closed`: `steps` of the episode.
- `error`: `code` (one of `ERROR_CODES`), `message` (what was wrong and how to fix it),
  `request` (the offending message's type when known). The connection stays open unless the
  code is in `FATAL_ERROR_CODES`.

Client → server: `reset` (`instruction`, optional `episode_id`, optional `intrinsics`),
`step` (`image`, optional `timestamp`, optional `pose`), `observe` (the same fields: a frame
between two calls, see `observe_between`), `close`.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 2

# Habitat's discrete action ids (STOP=0, MOVE_FORWARD=1, TURN_LEFT=2, TURN_RIGHT=3).
STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3

CLIENT_MESSAGES = ("reset", "step", "observe", "close")
SERVER_MESSAGES = ("metadata", "reset_ok", "actions", "observed", "closed", "error")

ERROR_CODES = (
    "bad_message",  # not msgpack, not a map, or no string "type"
    "unknown_type",  # "type" is not one of CLIENT_MESSAGES
    "missing_field",  # a required field is absent
    "bad_field",  # a field has the wrong type or value
    "bad_image",  # the image cannot be decoded
    "image_size",  # the image is too large or not the size declared at reset
    "not_reset",  # step before reset
    "out_of_turn",  # an observe where the model expects a step's frame, or a step where it expects an observe
    "episode_limit",  # the episode reached the server's max_episode_steps; reset
    "too_many_sessions",  # the server is full (fatal: the connection is closed)
    "idle_timeout",  # no message for too long (fatal)
    "internal",  # the model raised; the session must be reset
)
FATAL_ERROR_CODES = ("too_many_sessions", "idle_timeout")

# dtype strings an array may carry: plain numeric types only (no object, no void, no strings).
ALLOWED_DTYPES = frozenset(
    np.dtype(t).str for t in ("u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8", "?")
)
_ARRAY_KEY = "__ndarray__"


class ProtocolError(ValueError):
    """A message that does not follow this protocol; `code` is one of `ERROR_CODES`."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        little = obj.astype(obj.dtype.newbyteorder("<")) if obj.dtype.byteorder == ">" else obj
        if little.dtype.str not in ALLOWED_DTYPES:
            raise TypeError(f"arrays of dtype {obj.dtype} cannot be sent; use one of {sorted(ALLOWED_DTYPES)}")
        little = little if little.flags.c_contiguous else little.copy(order="C")  # keeps 0-d arrays 0-d
        return {_ARRAY_KEY: True, "dtype": little.dtype.str, "shape": list(little.shape), "data": little.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} in a message; use dicts, lists, str, numbers, bytes, ndarrays")


def _decode_array(obj: dict) -> np.ndarray:
    dtype, shape, data = obj.get("dtype"), obj.get("shape"), obj.get("data")
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise ProtocolError("bad_field", f"array dtype {dtype!r} is not allowed; use one of {sorted(ALLOWED_DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ProtocolError("bad_field", f"array shape {shape!r} must be a list of non-negative ints")
    if len(shape) > 8:
        raise ProtocolError("bad_field", f"array has {len(shape)} dimensions; at most 8 are allowed")
    if not isinstance(data, bytes):
        raise ProtocolError("bad_field", "array data must be bytes")
    itemsize = np.dtype(dtype).itemsize
    count = 1
    for s in shape:
        count *= s
    if count * itemsize != len(data):
        raise ProtocolError(
            "bad_field", f"array of shape {shape} and dtype {dtype} needs {count * itemsize} bytes, got {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(tuple(shape))


def _decode_hook(obj: dict) -> Any:
    if obj.get(_ARRAY_KEY) is True:
        return _decode_array(obj)
    return obj


def pack(message: dict) -> bytes:
    """One message (a dict, values: dict/list/str/int/float/bool/None/bytes/ndarray) → msgpack bytes."""
    if not isinstance(message, dict):
        raise TypeError(f"a message must be a dict, got {type(message).__name__}")
    return msgpack.packb(message, default=_encode_default, use_bin_type=True)


def unpack(data: bytes, max_bytes: int | None = None) -> dict:
    """msgpack bytes → one message dict with arrays restored (read-only ndarray views).

    Raises `ProtocolError("bad_message")` for anything that is not a single msgpack map with a
    string `"type"`, and `ProtocolError("bad_field")` for a malformed array.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("bad_message", "messages must be binary frames holding msgpack, got a text frame")
    if max_bytes is not None and len(data) > max_bytes:
        raise ProtocolError("bad_message", f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        message = msgpack.unpackb(
            bytes(data), raw=False, strict_map_key=True, object_hook=_decode_hook
        )
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for corrupt input
        raise ProtocolError("bad_message", f"message is not valid msgpack ({describe_error(exc)})") from None
    if not isinstance(message, dict):
        raise ProtocolError("bad_message", f"a message must be a msgpack map, got {type(message).__name__}")
    if not isinstance(message.get("type"), str):
        raise ProtocolError("bad_message", 'a message must have a string "type" field')
    return message


def describe_error(exc: Exception) -> str:
    """`Type: message`, or what the type means where the library gives no message (msgpack's
    FormatError for a byte that starts no msgpack value)."""
    text = str(exc) or {"FormatError": "a byte that starts no msgpack value",
                        "StackError": "nesting too deep"}.get(type(exc).__name__, "no detail given")
    return f"{type(exc).__name__}: {text}"


def error_message(code: str, message: str, request: str | None = None) -> dict:
    """The `error` message a server sends (code from `ERROR_CODES`)."""
    if code not in ERROR_CODES:
        raise ValueError(f"unknown error code {code!r}; use one of {ERROR_CODES}")
    return {"type": "error", "code": code, "message": message, "request": request}
