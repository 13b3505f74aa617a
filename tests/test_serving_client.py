"""The torch-free client package: wire codec, image codec, the fixed-rate loop, its dependencies."""

from __future__ import annotations

import ast
import sys
import time
from concurrent.futures import Future
from pathlib import Path

import msgpack
import numpy as np
import pytest
from adageovln_client import (
    STOP,
    ProtocolError,
    StepResult,
    decode_image,
    encode_image,
    pack,
    resize_image,
    run_fixed_rate,
    unpack,
)
from adageovln_client.protocol import ALLOWED_DTYPES
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

CLIENT_ROOT = Path(__file__).resolve().parents[1] / "packages" / "adageovln-client"
CLIENT_DEPENDENCIES = {"numpy", "msgpack", "websockets", "PIL"}


# ---------------------------------------------------------------------------------------- codec
@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(
        dtype=st.sampled_from(sorted(ALLOWED_DTYPES)),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
    )
)
def test_arrays_round_trip_exactly_with_dtype_and_shape(array):
    out = unpack(pack({"type": "step", "nested": {"a": [array]}}))["nested"]["a"][0]
    assert out.dtype == array.dtype and out.shape == array.shape
    assert out.tobytes() == array.tobytes()


def test_big_endian_and_non_contiguous_arrays_arrive_as_the_same_values():
    a = np.arange(12, dtype=">f4").reshape(3, 4)[:, ::2]
    out = unpack(pack({"type": "x", "a": a}))["a"]
    assert out.dtype == np.dtype("<f4") and np.array_equal(out, a)


def test_object_arrays_and_python_objects_are_refused_by_the_encoder():
    with pytest.raises(TypeError, match="dtype object"):
        pack({"type": "x", "a": np.array([object()])})
    with pytest.raises(TypeError, match="cannot encode set"):
        pack({"type": "x", "a": {1, 2}})


@pytest.mark.parametrize(
    "array, match",
    [
        ({"__ndarray__": True, "dtype": "|O", "shape": [1], "data": b"\0" * 8}, "dtype"),
        ({"__ndarray__": True, "dtype": "<f4", "shape": [3], "data": b"\0" * 8}, "needs 12 bytes"),
        ({"__ndarray__": True, "dtype": "<f4", "shape": [-1], "data": b""}, "non-negative"),
        ({"__ndarray__": True, "dtype": "<f4", "shape": [1] * 9, "data": b"\0" * 4}, "at most 8"),
        ({"__ndarray__": True, "dtype": "<f4", "shape": [1], "data": "text"}, "bytes"),
    ],
)
def test_malformed_arrays_are_protocol_errors(array, match):
    with pytest.raises(ProtocolError, match=match) as info:
        unpack(msgpack.packb({"type": "step", "image": array}, use_bin_type=True))
    assert info.value.code == "bad_field"


@pytest.mark.parametrize(
    "data, match",
    [
        (b"\xc1", "not valid msgpack"),
        (msgpack.packb([1, 2]), "must be a msgpack map"),
        (msgpack.packb({"kind": "step"}), 'string "type"'),
        (msgpack.packb({1: "x", "type": "step"}), "not valid msgpack"),
        ("text frame", "binary frames"),
        (pack({"type": "step", "x": b"0" * 100})[:-10], "not valid msgpack"),
    ],
)
def test_messages_that_are_not_protocol_maps_are_bad_messages(data, match):
    with pytest.raises(ProtocolError, match=match) as info:
        unpack(data)
    assert info.value.code == "bad_message"


# ---------------------------------------------------------------------------------------- images
def _frame(h=48, w=64, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


@pytest.mark.parametrize("fmt", ["raw", "png"])
def test_lossless_formats_give_back_the_exact_pixels(fmt):
    rgb = _frame()
    out = decode_image(unpack(pack({"type": "step", "image": encode_image(rgb, fmt)}))["image"], 10**6)
    assert out.dtype == np.uint8 and np.array_equal(out, rgb) and out.flags.writeable


def test_jpeg_is_close_and_much_smaller_than_raw_for_a_smooth_image():
    y, x = np.mgrid[0:120, 0:160]
    rgb = np.stack([x * 255 // 159, y * 255 // 119, (x + y) * 255 // 278], -1).astype(np.uint8)
    encoded = encode_image(rgb, "jpeg", quality=90)
    out = decode_image(encoded, 10**6)
    assert out.shape == rgb.shape
    assert np.abs(out.astype(int) - rgb).mean() < 3.0
    assert len(encoded["data"]) * 5 < rgb.nbytes


def test_decode_refuses_oversized_images_before_decompressing():
    encoded = encode_image(_frame(100, 100), "png")
    with pytest.raises(ProtocolError, match="more than the server's 9999 pixels") as info:
        decode_image(encoded, 9999)
    assert info.value.code == "image_size"
    assert decode_image(encoded, 10000).shape == (100, 100, 3)


@pytest.mark.parametrize(
    "value, code",
    [
        ({"format": "png", "data": b"not a png"}, "bad_image"),
        ({"format": "png", "data": encode_image(_frame(), "jpeg")["data"]}, "bad_image"),
        ({"format": "gif", "data": b"GIF89a"}, "bad_image"),
        ({"format": "png"}, "bad_image"),
        (np.zeros((4, 4), np.uint8), "bad_image"),
        (np.zeros((4, 4, 3), np.float32), "bad_image"),
        (np.zeros((0, 4, 3), np.uint8), "image_size"),
        ("a string", "bad_image"),
    ],
)
def test_undecodable_images_are_protocol_errors(value, code):
    with pytest.raises(ProtocolError) as info:
        decode_image(value, 10**6)
    assert info.value.code == code


def test_resize_image_gives_the_requested_size_and_keeps_a_constant_image_constant():
    rgb = np.full((60, 80, 3), 77, np.uint8)
    out = resize_image(rgb, (64, 64))
    assert out.shape == (64, 64, 3) and out.dtype == np.uint8 and (out == 77).all()
    assert resize_image(rgb, (60, 80)) is rgb
    with pytest.raises(ValueError, match=r"uint8 \[H, W, 3\]"):
        resize_image(rgb.astype(np.float32), (64, 64))


# ---------------------------------------------------------------------------------------- loop
class _ScriptedClient:
    """Answers step_async with scripted chunks after `delay` seconds of (fake) inference."""

    def __init__(self, chunks, clock):
        self.chunks = list(chunks)
        self.clock = clock
        self.sent_at: list[float] = []
        self.frames: list[int] = []

    def step_async(self, frame):
        self.sent_at.append(self.clock.now)
        self.frames.append(int(frame[0, 0, 0]))
        future = Future()
        chunk = self.chunks.pop(0)
        future.set_result(StepResult(actions=chunk, step=len(self.sent_at) - 1, latency={}, kv_bytes=0,
                                     prompt_tokens=0, action_logits=np.zeros(4, np.float32)))
        return future


class _FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now

    def sleep(self, seconds):
        self.now += seconds


@pytest.mark.parametrize("request_ahead", [0, 1, 2])
def test_fixed_rate_loop_executes_chunks_in_order_at_the_rate_and_stops(request_ahead):
    clock = _FakeClock()
    client = _ScriptedClient([[1, 1, 2], [3, 1], [1, STOP], [1]], clock)
    executed: list[tuple[float, int]] = []
    frame_counter = iter(range(100))

    def capture():
        return np.full((4, 4, 3), next(frame_counter), np.uint8)

    report = run_fixed_rate(
        client, capture, lambda a: executed.append((clock.now, a)), rate_hz=4.0,
        request_ahead=request_ahead, clock=clock, sleep=clock.sleep,
    )
    assert report.stopped and report.actions == [1, 1, 2, 3, 1, 1, STOP]
    assert [a for _, a in executed] == report.actions
    times = [t for t, _ in executed]
    assert np.allclose(np.diff(times), 0.25)  # one primitive per tick, never late (instant answers)
    # with request_ahead=2 the frame after [1, STOP] is already in flight when STOP starts
    assert report.late_ticks == 0 and report.requests == len(client.sent_at) == (4 if request_ahead == 2 else 3)
    # the next request leaves when `request_ahead` primitives of the chunk are left to start
    chunk_starts = [times[0], times[3], times[5]]
    if request_ahead == 0:
        assert client.sent_at[1:] == pytest.approx([chunk_starts[1], chunk_starts[2]])
    else:
        expected = [times[3 - request_ahead], times[5 - min(request_ahead, 2)]]
        assert client.sent_at[1:3] == pytest.approx(expected)


def test_fixed_rate_loop_counts_late_ticks_when_answers_are_slow():
    class SlowClient(_ScriptedClient):
        def step_async(self, frame):
            future = super().step_async(frame)
            self.clock.now += 0.6  # inference longer than two ticks, and request_ahead=0
            return future

    clock = _FakeClock()
    client = SlowClient([[1], [1], [STOP]], clock)
    report = run_fixed_rate(client, lambda: np.zeros((2, 2, 3), np.uint8), lambda a: None, rate_hz=4.0,
                            request_ahead=0, clock=clock, sleep=clock.sleep)
    assert report.actions == [1, 1, STOP] and report.late_ticks == 3


def test_fixed_rate_loop_ends_after_max_requests_without_stop():
    clock = _FakeClock()
    client = _ScriptedClient([[1]] * 10, clock)
    report = run_fixed_rate(client, lambda: np.zeros((2, 2, 3), np.uint8), lambda a: None, rate_hz=10.0,
                            max_requests=4, clock=clock, sleep=clock.sleep)
    assert report.requests == 4 and report.actions == [1, 1, 1, 1] and not report.stopped


def test_fixed_rate_loop_with_real_time_keeps_the_period():
    clock = _FakeClock()
    client = _ScriptedClient([[1, 1, 1, STOP]], clock)
    starts = []
    run_fixed_rate(client, lambda: np.zeros((2, 2, 3), np.uint8), lambda a: starts.append(time.monotonic()),
                   rate_hz=50.0)
    assert len(starts) == 4 and min(np.diff(starts)) > 0.015


# ---------------------------------------------------------------------------------------- dependencies
def _top_level_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_the_client_package_imports_only_its_four_dependencies_and_the_standard_library():
    files = sorted((CLIENT_ROOT / "src" / "adageovln_client").glob("*.py"))
    assert len(files) >= 5
    for path in files:
        extra = _top_level_imports(path) - CLIENT_DEPENDENCIES - set(sys.stdlib_module_names) - {"adageovln_client"}
        assert not extra, f"{path.name} imports {extra}"


def test_the_ros2_example_uses_only_the_client_and_ros_messages():
    path = CLIENT_ROOT / "examples" / "ros2_navigation_node.py"
    imports = _top_level_imports(path)
    allowed = {"adageovln_client", "numpy", "rclpy", "sensor_msgs", "geometry_msgs"} | set(sys.stdlib_module_names)
    assert "adageovln_client" in imports and "rclpy" in imports
    assert imports <= allowed, imports - allowed


def test_the_client_pyproject_declares_exactly_the_allowed_dependencies():
    import tomllib

    project = tomllib.loads((CLIENT_ROOT / "pyproject.toml").read_text())["project"]
    assert project["name"] == "adageovln-client"
    names = {d.split(">")[0].split("=")[0].split("<")[0].strip().lower() for d in project["dependencies"]}
    assert names == {"numpy", "msgpack", "websockets", "pillow"}
