"""Camera frames on the wire: resizing, encoding (raw / PNG / JPEG) and bounded decoding.

A frame is `uint8 [H, W, 3]` RGB. An encoded image inside a `step` message is either the raw
array itself or the map `{"format": "png" | "jpeg", "data": <bytes>}`. PNG and raw are lossless
(the server sees exactly the client's pixels); JPEG trades exactness for ~10x fewer bytes.
`decode_image` is what the server runs: it reads the header first and refuses oversized images
before decompressing them.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, UnidentifiedImageError

from adageovln_client.protocol import ProtocolError, describe_error

IMAGE_FORMATS = ("raw", "png", "jpeg")


def check_rgb(rgb: np.ndarray, name: str = "image") -> np.ndarray:
    """Return `rgb` if it is `uint8 [H, W, 3]`, else raise a ValueError naming the fix."""
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        shape = getattr(rgb, "shape", None)
        dtype = getattr(rgb, "dtype", type(rgb).__name__)
        raise ValueError(f"{name} must be an RGB array uint8 [H, W, 3], got shape {shape} dtype {dtype}")
    return rgb


def resize_image(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """`uint8 [H, W, 3]` → `uint8 [h, w, 3]` with `size = (h, w)` (bilinear, Pillow)."""
    check_rgb(rgb)
    h, w = (int(v) for v in size)
    if h <= 0 or w <= 0:
        raise ValueError(f"resize_image: size must be positive (h, w), got {size}")
    if rgb.shape[:2] == (h, w):
        return rgb
    return np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR))


def encode_image(rgb: np.ndarray, fmt: str = "png", quality: int = 90):
    """A frame → the value of a `step` message's `image` field.

    `fmt`: "raw" (the array as typed binary), "png" (lossless) or "jpeg" (`quality` 1..95).
    """
    check_rgb(rgb)
    if fmt == "raw":
        return np.ascontiguousarray(rgb)
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"unknown image format {fmt!r}; use one of {IMAGE_FORMATS}")
    buffer = io.BytesIO()
    if fmt == "png":
        Image.fromarray(rgb).save(buffer, format="PNG", compress_level=1)
    else:
        Image.fromarray(rgb).save(buffer, format="JPEG", quality=int(quality))
    return {"format": fmt, "data": buffer.getvalue()}


def decode_image(value, max_pixels: int) -> np.ndarray:
    """The `image` field of a `step` message → a writable `uint8 [H, W, 3]` array.

    Raises `ProtocolError` with code "bad_image" (undecodable, wrong type or channels) or
    "image_size" (more than `max_pixels` pixels, checked before decompression).
    """
    if isinstance(value, np.ndarray):
        if value.dtype != np.uint8 or value.ndim != 3 or value.shape[2] != 3:
            raise ProtocolError(
                "bad_image", f"a raw image must be uint8 [H, W, 3], got dtype {value.dtype} shape {list(value.shape)}"
            )
        _check_pixels(value.shape[0], value.shape[1], max_pixels)
        return value.copy()  # the decoded message's arrays are read-only views of its bytes
    if not isinstance(value, dict) or set(value) != {"format", "data"}:
        raise ProtocolError(
            "bad_image",
            'image must be a uint8 [H, W, 3] array or {"format": "png"|"jpeg", "data": bytes} '
            "(see adageovln_client.encode_image)",
        )
    fmt, data = value["format"], value["data"]
    if fmt not in ("png", "jpeg") or not isinstance(data, bytes):
        raise ProtocolError("bad_image", f'encoded image needs "format" png or jpeg and bytes "data", got {fmt!r}')
    try:
        with Image.open(io.BytesIO(data), formats=["PNG" if fmt == "png" else "JPEG"]) as image:
            width, height = image.size
            _check_pixels(height, width, max_pixels)
            rgb = np.array(image.convert("RGB"))
    except ProtocolError:
        raise
    except UnidentifiedImageError:  # its message shows the BytesIO object, which says nothing
        raise ProtocolError("bad_image", f"the {len(data)} bytes of \"data\" are not a {fmt} image "
                            "(send the encoded file, see adageovln_client.encode_image)") from None
    except Exception as exc:  # Pillow raises many types for corrupt data
        raise ProtocolError("bad_image", f"cannot decode the {fmt} image ({describe_error(exc)})") from None
    return rgb


def _check_pixels(height: int, width: int, max_pixels: int) -> None:
    if height <= 0 or width <= 0:
        raise ProtocolError("image_size", f"image is empty ({height}x{width})")
    if height * width > max_pixels:
        raise ProtocolError(
            "image_size",
            f"image of {height}x{width} has more than the server's {max_pixels} pixels; "
            "resize it first (adageovln_client.resize_image to the metadata's image_size)",
        )
