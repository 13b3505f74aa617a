"""Torch-free robot client for the adageovln policy server.

Dependencies: numpy, msgpack, websockets, Pillow. The wire format (`protocol`) and the image
codec (`images`) are also what the server itself uses, so both sides cannot drift apart.
"""

from adageovln_client.client import API_KEY_HEADER, PolicyClient, ServerError, StepResult
from adageovln_client.images import IMAGE_FORMATS, decode_image, encode_image, resize_image
from adageovln_client.loop import LoopReport, run_fixed_rate
from adageovln_client.protocol import (
    MOVE_FORWARD,
    PROTOCOL_VERSION,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    ProtocolError,
    pack,
    unpack,
)

__version__ = "0.1.0"

__all__ = [
    "API_KEY_HEADER",
    "IMAGE_FORMATS",
    "MOVE_FORWARD",
    "PROTOCOL_VERSION",
    "STOP",
    "TURN_LEFT",
    "TURN_RIGHT",
    "LoopReport",
    "PolicyClient",
    "ProtocolError",
    "ServerError",
    "StepResult",
    "decode_image",
    "encode_image",
    "pack",
    "resize_image",
    "run_fixed_rate",
    "unpack",
]
