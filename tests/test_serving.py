"""The policy server over loopback (127.0.0.1): sessions, isolation, errors, limits, API key, fuzz."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from adageovln_client import PolicyClient, ServerError, encode_image, pack, unpack
from adageovln_client.protocol import ERROR_CODES
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.serving import PolicyServer, ServerConfig, ServerThread

INSTRUCTIONS = (
    "Walk past the table, turn left at the door and stop in front of the sofa.",
    "Go up the stairs, pass the plant on your right and wait at the bedroom doorway.",
)
STEPS = 4
CLIENT_SRC = Path(__file__).resolve().parents[1] / "packages" / "adageovln-client" / "src"


def _frames(n=STEPS, seed=0, shape=(60, 80, 3)):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=shape, dtype=np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("tiny_policy")
    AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0}).save_pretrained(folder)
    yield folder
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def policy(checkpoint):
    return AdaGeoVLNPolicy.from_pretrained(checkpoint)


@pytest.fixture(scope="module")
def running(policy):
    with ServerThread(PolicyServer(policy, ServerConfig(port=0, torch_threads=1, max_sessions=6), name="tiny-test")) as server:
        yield server


def _in_process(policy, instruction, frames):
    agent = Agent(policy)
    agent.reset(instruction)
    actions = [agent.act(f) for f in frames]
    return actions, [d.first_logits.numpy() for d in agent.decisions]


def _episode(url, instruction, frames, fmt="png", **connect_kwargs):
    with PolicyClient.connect(url, **connect_kwargs) as client:
        client.reset(instruction, episode_id="ep")
        results = [client.step(f, image_format=fmt) for f in frames]
    return [r.actions for r in results], [r.action_logits for r in results], results


def _raw(url, headers=None):
    ws = connect(url, additional_headers=headers or {}, open_timeout=10, max_size=2**24)
    metadata = unpack(ws.recv(timeout=10))
    assert metadata["type"] == "metadata"
    return ws


def _send(ws, data):
    ws.send(data)
    return unpack(ws.recv(timeout=30))


def _healthz(running):
    with urllib.request.urlopen(f"http://127.0.0.1:{running.server.port}/healthz", timeout=10) as response:
        assert response.headers["Content-Type"] == "application/json"
        return json.loads(response.read())


def _wait_for_sessions(running, n, timeout=10.0):
    deadline = time.monotonic() + timeout
    while len(running.server.sessions) != n and time.monotonic() < deadline:
        time.sleep(0.02)
    return len(running.server.sessions)


def _side_by_side(url, frames):
    """Two clients, each its own instruction and frames, stepping at the same time → their results."""
    out: list = [None, None]
    barrier = threading.Barrier(2)

    def run(i):
        with PolicyClient.connect(url) as client:
            client.reset(INSTRUCTIONS[i])
            barrier.wait()
            out[i] = [client.step(f) for f in frames[i]]

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    return out


# ---------------------------------------------------------------------------------------- sessions
def test_metadata_comes_first_and_describes_the_model(running, policy):
    with PolicyClient.connect(running.url) as client:
        m = client.metadata
    assert m["protocol_version"] == 2 and m["server_version"] == "0.1.0"
    assert m["model"]["name"] == "tiny-test" and m["model"]["preset"] == "tiny"
    assert m["action_space"]["names"] == ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"]
    assert m["image_size"] == list(policy.processor.config.image_size)
    assert m["actions_per_call"] == policy.processor.config.actions_per_call
    assert m["observe_between"] is (policy.processor.config.actions_per_call > 1)
    assert m["limits"]["max_sessions"] == 6 and m["session_id"]


def test_a_served_episode_equals_the_in_process_agent_with_every_latency_part(running, policy):
    frames = _frames()
    expected_actions, expected_logits = _in_process(policy, INSTRUCTIONS[0], frames)
    actions, logits, results = _episode(running.url, INSTRUCTIONS[0], frames, fmt="raw")
    assert actions == expected_actions
    assert all(np.array_equal(a, b) for a, b in zip(logits, expected_logits))
    assert [r.step for r in results] == list(range(STEPS))
    for r in results:
        lat = r.latency
        assert all(lat[k] >= 0 for k in ("decode_s", "queue_s", "gfm_s", "retention_s", "vlm_s", "server_s"))
        assert lat["gfm_s"] > 0 and lat["vlm_s"] > 0
        assert lat["server_s"] >= lat["inference_s"] >= lat["gfm_s"] + lat["vlm_s"]
        assert lat["round_trip_s"] >= lat["server_s"]
    assert results[-1].kv_bytes > results[0].kv_bytes > 0  # full retention: memory grows


def test_two_concurrent_sessions_give_exactly_what_each_gets_alone(running, policy):
    frames = [_frames(seed=1), _frames(seed=2)]
    alone = [_in_process(policy, INSTRUCTIONS[i], frames[i]) for i in range(2)]
    assert not all(np.array_equal(a, b) for a, b in zip(alone[0][1], alone[1][1]))
    out = _side_by_side(running.url, frames)
    for i in range(2):
        assert [r.actions for r in out[i]] == alone[i][0]
        assert all(np.array_equal(r.action_logits, b) for r, b in zip(out[i], alone[i][1]))
    # they really were served side by side: one of them waited for the other at least once
    assert max(r.latency["queue_s"] for o in out for r in o) > 0.005


def test_two_workers_step_two_sessions_at_once_with_the_same_results(policy):
    frames = [_frames(seed=4), _frames(seed=5)]
    alone = [_in_process(policy, INSTRUCTIONS[i], frames[i]) for i in range(2)]
    config = ServerConfig(port=0, torch_threads=1, workers=2)
    with ServerThread(PolicyServer(policy, config, name="tiny-test")) as running:
        assert len(running.server.scheduler._threads) == 2
        out = _side_by_side(running.url, frames)
    for i in range(2):
        assert [r.actions for r in out[i]] == alone[i][0]
        assert all(np.array_equal(r.action_logits, b) for r, b in zip(out[i], alone[i][1]))
    with pytest.raises(ValueError, match="workers"):
        ServerConfig(workers=0)


def test_reset_starts_a_fresh_episode_in_the_same_session(running, policy):
    frames = _frames(3, seed=3)
    expected = _in_process(policy, INSTRUCTIONS[1], frames)
    with PolicyClient.connect(running.url) as client:
        client.reset(INSTRUCTIONS[0])
        client.step(frames[0])
        client.step(frames[1])
        assert client.reset(INSTRUCTIONS[1])["step"] == 0
        results = [client.step(f) for f in frames]
    assert [r.actions for r in results] == expected[0] and [r.step for r in results] == [0, 1, 2]
    assert all(np.array_equal(r.action_logits, e) for r, e in zip(results, expected[1]))


def test_jpeg_frames_are_served(running):
    with PolicyClient.connect(running.url) as client:
        client.reset(INSTRUCTIONS[0])
        result = client.step(_frames(1)[0], image_format="jpeg", timestamp=12.5, pose={"position": [0, 0, 1]})
    assert result.timestamp == 12.5 and len(result.actions) == 1 and 0 <= result.actions[0] <= 3


@pytest.mark.parametrize("request_ahead", [0, 1])
def test_the_fixed_rate_loop_drives_a_served_episode(running, policy, request_ahead):
    from adageovln_client import run_fixed_rate

    frames = _frames(3, seed=8)
    expected, _ = _in_process(policy, INSTRUCTIONS[0], frames)
    captured = iter(frames)
    executed: list[int] = []
    with PolicyClient.connect(running.url) as client:
        client.reset(INSTRUCTIONS[0])
        report = run_fixed_rate(client, lambda: next(captured), executed.append, rate_hz=50.0,
                                request_ahead=request_ahead, max_requests=3)
    flat = [a for chunk in expected for a in chunk]
    flat = flat[: flat.index(0) + 1] if 0 in flat else flat  # the loop ends at STOP
    assert executed == report.actions == flat and report.stopped == (0 in flat)


def test_healthz_reports_sessions(running):
    before = _healthz(running)
    assert before["status"] == "ok" and before["model"] == "tiny-test" and before["max_sessions"] == 6
    with PolicyClient.connect(running.url):
        assert _healthz(running)["sessions"] == before["sessions"] + 1
    assert _wait_for_sessions(running, before["sessions"]) == before["sessions"]


# ---------------------------------------------------------------------------------------- bad input
def _bad_inputs():
    ok_image = encode_image(_frames(1)[0], "png")
    reset = {"type": "reset", "instruction": INSTRUCTIONS[0]}
    return [
        ("not msgpack", b"\xc1\xc1", "bad_message"),
        ("text frame", "hello", "bad_message"),
        ("truncated", pack({"type": "step", "image": ok_image})[:-7], "bad_message"),
        ("a list", msgpack.packb([1, 2, 3]), "bad_message"),
        ("no type", msgpack.packb({"instruction": "x"}), "bad_message"),
        ("unknown type", pack({"type": "fly"}), "unknown_type"),
        ("reset without instruction", pack({"type": "reset"}), "missing_field"),
        ("reset with a number", pack({"type": "reset", "instruction": 3}), "bad_field"),
        ("reset with blank text", pack({"type": "reset", "instruction": "   "}), "bad_field"),
        ("reset with a huge text", pack({"type": "reset", "instruction": "go " * 3000}), "bad_field"),
        ("intrinsics lacking fx", pack({**reset, "intrinsics": {"width": 80, "height": 60}}), "missing_field"),
        ("step before reset", pack({"type": "step", "image": ok_image}), "not_reset"),
    ]


def _bad_steps():
    return [
        ("step without image", pack({"type": "step"}), "missing_field"),
        ("undecodable png", pack({"type": "step", "image": {"format": "png", "data": b"\x89PNG garbage"}}), "bad_image"),
        ("float image", pack({"type": "step", "image": np.zeros((60, 80, 3), np.float32)}), "bad_image"),
        ("gray image", pack({"type": "step", "image": np.zeros((60, 80), np.uint8)}), "bad_image"),
        ("wrong-size image", pack({"type": "step", "image": encode_image(_frames(1, shape=(48, 64, 3))[0])}), "image_size"),
        ("huge image", pack({"type": "step", "image": np.zeros((1300, 1900, 3), np.uint8)}), "image_size"),
        ("bad array header", msgpack.packb({"type": "step", "image": {"__ndarray__": True, "dtype": "|O",
                                            "shape": [1], "data": b"x"}}), "bad_field"),
        ("timestamp as text", pack({"type": "step", "image": encode_image(_frames(1)[0]), "timestamp": "now"}), "bad_field"),
        ("pose position of two numbers", pack({"type": "step", "image": encode_image(_frames(1)[0]),
                                               "pose": {"position": [1.0, 2.0]}}), "bad_field"),
        ("a position where the episode's first frame had none", pack({
            "type": "step", "image": encode_image(_frames(1)[0]), "pose": {"position": [0.0, 0.0, 0.0]}}), "bad_field"),
    ]


def test_every_bad_input_gets_its_error_and_the_session_goes_on(running, policy):
    frames = _frames(3, seed=4)
    expected = _in_process(policy, INSTRUCTIONS[0], frames)
    other_frames = _frames(2, seed=6)
    other_expected = _in_process(policy, INSTRUCTIONS[1], other_frames)
    other = PolicyClient.connect(running.url)  # a well-behaved neighbour, mid-episode meanwhile
    other.reset(INSTRUCTIONS[1])
    other_first = other.step(other_frames[0])
    ws = _raw(running.url)
    try:
        for name, data, code in _bad_inputs():
            answer = _send(ws, data)
            assert answer["type"] == "error" and answer["code"] == code, (name, answer)
            assert answer["message"]
        assert _send(ws, pack({"type": "reset", "instruction": INSTRUCTIONS[0]}))["type"] == "reset_ok"
        first = _send(ws, pack({"type": "step", "image": encode_image(frames[0])}))
        assert first["type"] == "actions"
        for name, data, code in _bad_steps():
            answer = _send(ws, data)
            assert answer["type"] == "error" and answer["code"] == code, (name, answer)
        # the rejected steps left no trace: the episode goes on exactly as without them
        rest = [_send(ws, pack({"type": "step", "image": encode_image(f)})) for f in frames[1:]]
        actions = [first["actions"]] + [r["actions"] for r in rest]
        assert actions == expected[0] and [r["step"] for r in rest] == [1, 2]
        assert np.array_equal(rest[-1]["action_logits"], expected[1][-1])
        assert _send(ws, pack({"type": "close"})) == {"type": "closed", "steps": 3}
        other_second = other.step(other_frames[1])
        assert [other_first.actions, other_second.actions] == other_expected[0]
        assert np.array_equal(other_second.action_logits, other_expected[1][1])
    finally:
        ws.close()
        other.close()


def test_intrinsics_fix_the_frame_size_of_the_episode(running):
    intrinsics = {"width": 80, "height": 60, "fx": 70.0, "fy": 70.0, "cx": 40.0, "cy": 30.0}
    with PolicyClient.connect(running.url) as client:
        client.reset(INSTRUCTIONS[0], intrinsics=intrinsics)
        with pytest.raises(ServerError, match="declared by the reset's intrinsics") as info:
            client.step(_frames(1, shape=(64, 64, 3))[0])
        assert info.value.code == "image_size"
        assert client.step(_frames(1)[0]).step == 0
        with pytest.raises(ServerError) as info:
            client.reset(INSTRUCTIONS[0], intrinsics={**intrinsics, "width": 5000, "height": 5000})
        assert info.value.code == "image_size"
        with pytest.raises(ServerError) as info:
            client.reset(INSTRUCTIONS[0], intrinsics={**intrinsics, "fx": float("nan")})
        assert info.value.code == "bad_field"


def test_an_oversized_message_closes_only_that_connection(policy):
    config = ServerConfig(port=0, torch_threads=1, max_message_bytes=50_000)
    with ServerThread(PolicyServer(policy, config)) as server:
        ws = _raw(server.url)
        ws.send(pack({"type": "step", "image": np.zeros((200, 200, 3), np.uint8)}))
        with pytest.raises(ConnectionClosed) as info:
            ws.recv(timeout=10)
        assert info.value.rcvd.code == 1009
        actions, _, _ = _episode(server.url, INSTRUCTIONS[0], _frames(1))
        assert len(actions) == 1
        assert _wait_for_sessions(server, 0) == 0


def test_a_full_server_refuses_the_next_session_and_serves_again_when_one_leaves(policy):
    with ServerThread(PolicyServer(policy, ServerConfig(port=0, torch_threads=1, max_sessions=2))) as server:
        first, second = PolicyClient.connect(server.url), PolicyClient.connect(server.url)
        ws = connect(server.url, open_timeout=10)
        answer = unpack(ws.recv(timeout=10))
        assert answer["type"] == "error" and answer["code"] == "too_many_sessions"
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=10)
        first.close()
        assert _wait_for_sessions(server, 1) == 1
        third = PolicyClient.connect(server.url)
        third.reset(INSTRUCTIONS[0])
        assert len(third.step(_frames(1)[0]).actions) == 1
        second.close()
        third.close()


def test_an_idle_session_is_closed_with_a_message(policy):
    with ServerThread(PolicyServer(policy, ServerConfig(port=0, torch_threads=1, idle_timeout_s=0.3))) as server:
        ws = _raw(server.url)
        answer = unpack(ws.recv(timeout=10))
        assert answer["code"] == "idle_timeout"
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=10)
        assert _wait_for_sessions(server, 0) == 0


def test_the_episode_step_limit_asks_for_a_reset(policy):
    with (ServerThread(PolicyServer(policy, ServerConfig(port=0, torch_threads=1, max_episode_steps=2))) as server,
          PolicyClient.connect(server.url) as client):
        client.reset(INSTRUCTIONS[0])
        client.step(_frames(1)[0])
        client.step(_frames(1)[0])
        with pytest.raises(ServerError) as info:
            client.step(_frames(1)[0])
        assert info.value.code == "episode_limit"
        client.reset(INSTRUCTIONS[0])
        assert client.step(_frames(1)[0]).step == 0


# ---------------------------------------------------------------------------------------- API key
def test_the_api_key_is_enforced_and_healthz_stays_open(policy):
    config = ServerConfig(port=0, torch_threads=1, api_key="s3cret-key")
    with ServerThread(PolicyServer(policy, config)) as server:
        for key in (None, "wrong"):
            with pytest.raises(PermissionError, match="API key"):
                PolicyClient.connect(server.url, api_key=key, retries=0)
        with PolicyClient.connect(server.url, api_key="s3cret-key") as client:
            assert client.metadata["auth"] is True
            client.reset(INSTRUCTIONS[0])
            assert len(client.step(_frames(1)[0]).actions) == 1
        ws = connect(server.url, additional_headers={"Authorization": "Bearer s3cret-key"}, open_timeout=10)
        assert unpack(ws.recv(timeout=10))["type"] == "metadata"
        ws.close()
        assert _healthz(server)["status"] == "ok"


def test_a_public_address_needs_an_api_key():
    with pytest.raises(ValueError, match="set an API key"):
        ServerConfig(host="0.0.0.0")
    assert ServerConfig(host="0.0.0.0", api_key="k").host == "0.0.0.0"
    assert ServerConfig(host="::1").api_key is None
    with pytest.raises(KeyError, match="did you mean 'max_sessions'"):
        ServerConfig.from_dict({"max_session": 3})


def test_the_servers_stop_rules_are_the_agents(policy):
    frames = _frames(n=6, seed=3)
    plain, _ = _in_process(policy, INSTRUCTIONS[0], frames)
    assert 0 in {a for chunk in plain for a in chunk}  # the plain argmax stops, so a served rule shows
    for rule in ({"stop_threshold": float("inf")}, {"stop_after_forward": 2}):
        agent = Agent(policy, **rule)
        agent.reset(INSTRUCTIONS[0])
        expected = [agent.act(f) for f in frames]
        config = ServerConfig(port=0, torch_threads=1, **rule)
        with ServerThread(PolicyServer(policy, config, name="tiny-rules")) as server:
            actions, _, _ = _episode(server.url, INSTRUCTIONS[0], frames)
        assert actions == expected
        assert expected != plain
        if "stop_threshold" in rule:
            assert 0 not in {a for chunk in expected for a in chunk}
    with pytest.raises(ValueError, match="stop_after_forward must be >= 0"):
        PolicyServer(policy, ServerConfig(stop_after_forward=-1))


def test_the_served_route_distance_rule_answers_as_the_agent_with_it(policy, tmp_path):
    import math

    from adageovln.errors import DatasetError
    from adageovln.policy.route_distance import RouteDistanceModel

    frames = _frames(n=6, seed=3)
    RouteDistanceModel({}, math.log(0.25), "displacement", {"geometric_mean_m": 0.25}).save(tmp_path / "distance.json")
    rule = {"stop_threshold": float("inf")}  # only the route-distance rule STOPs
    agent = Agent(policy, **rule, route_distance=RouteDistanceModel.load(tmp_path / "distance.json"))
    agent.reset(INSTRUCTIONS[0])
    expected = [agent.act(f) for f in frames]
    never_agent = Agent(policy, **rule)
    never_agent.reset(INSTRUCTIONS[0])
    never = [never_agent.act(f) for f in frames]
    assert expected != never and 0 not in {a for chunk in never for a in chunk}
    config = ServerConfig(port=0, torch_threads=1, route_distance_model=str(tmp_path / "distance.json"), **rule)
    with ServerThread(PolicyServer(policy, config, name="tiny-distance")) as server:
        actions, _, _ = _episode(server.url, INSTRUCTIONS[0], frames)
    assert actions == expected
    with pytest.raises(DatasetError, match="not a readable route-distance model"):
        PolicyServer(policy, ServerConfig(route_distance_model=str(tmp_path / "missing.json")))


def test_the_served_goal_room_rule_answers_as_the_agent_with_it(checkpoint, policy, tmp_path):
    from adageovln.errors import ConfigError
    from adageovln.policy.goal_room import GoalRoomRule, GoalRoomWords

    frames = _frames(n=5, seed=4)
    words = GoalRoomWords(["kitchen", "bedroom", "hallway"], {"kitchen": 0, "bedroom": 1, "hallway": 2})
    words.save(tmp_path / "words.json")
    here = AdaGeoVLNPolicy.from_pretrained(checkpoint)
    here.add_subgoal_head(3, "here")
    with torch.no_grad():  # the head names the bedroom at every call
        here.subgoal_head.weight.zero_()
        here.subgoal_head.bias.copy_(torch.tensor([0.0, 20.0, 0.0]))
    rule = {"stop_threshold": float("inf")}  # only the goal-room rule STOPs
    agent = Agent(here, **rule, goal_room=GoalRoomRule(words, calls=2, threshold=0.9))
    agent.reset(INSTRUCTIONS[1])  # "... wait at the bedroom doorway."
    expected = [agent.act(f) for f in frames]
    assert [0 in chunk for chunk in expected] == [False, True, True, True, True]
    config = ServerConfig(port=0, torch_threads=1, goal_room_words=str(tmp_path / "words.json"), goal_room_calls=2,
                          goal_room_threshold=0.9, **rule)
    with ServerThread(PolicyServer(here, config, name="tiny-room")) as server:
        actions, _, _ = _episode(server.url, INSTRUCTIONS[1], frames)
    assert actions == expected
    with pytest.raises(ConfigError, match="--stop-in-goal-room .*target 'here'.*no sub-goal head"):
        PolicyServer(policy, ServerConfig(goal_room_words=str(tmp_path / "words.json")))
    with pytest.raises(ConfigError, match="--goal-room-calls .*calls >= 1"):
        PolicyServer(here, ServerConfig(goal_room_words=str(tmp_path / "words.json"), goal_room_calls=0))


def test_the_served_goal_detector_rule_answers_as_the_agent_with_it(policy, tmp_path):
    from adageovln.errors import CheckpointError, ConfigError
    from adageovln.policy.goal_detector import GoalDetector, GoalDetectorRule
    from adageovln.training.goal_detector_fit import world_detector_config

    frames = _frames(n=5, seed=5)
    instruction = "Walk out of the bedroom and stop by the red sofa."
    torch.manual_seed(0)
    detector = GoalDetector(world_detector_config(image_size=32, widths=(4, 8)))
    with torch.no_grad():  # it sees the red sofa at every frame, standing in a bedroom
        detector.head.weight.zero_()
        detector.head.bias.fill_(-20.0)
        detector.head.bias[detector.index["red sofa"]] = 20.0
        detector.room_head.weight.zero_()
        detector.room_head.bias.fill_(-20.0)
        detector.room_head.bias[detector.goal_room(instruction)] = 20.0
    detector.save(tmp_path / "detector")
    rule = {"stop_threshold": float("inf")}  # only the goal-detector rule STOPs
    agent = Agent(policy, **rule, goal_detector=GoalDetectorRule(GoalDetector.load(tmp_path / "detector"), 0.9, 3))
    agent.reset(instruction)
    expected = [agent.act(f) for f in frames]
    assert [0 in chunk for chunk in expected] == [False, False, True, True, True]
    config = ServerConfig(port=0, torch_threads=1, goal_detector=str(tmp_path / "detector"), goal_detector_threshold=0.9,
                          goal_detector_calls=3, **rule)
    with ServerThread(PolicyServer(policy, config, name="tiny-detector")) as server:
        actions, _, _ = _episode(server.url, instruction, frames)
    assert actions == expected
    with pytest.raises(CheckpointError, match="no goal detector"):
        PolicyServer(policy, ServerConfig(goal_detector=str(tmp_path / "missing")))
    with pytest.raises(ConfigError, match="--detector-calls: .*calls >= 1"):
        PolicyServer(policy, ServerConfig(goal_detector=str(tmp_path / "detector"), goal_detector_calls=0))


def test_served_positions_are_the_agent_s_odometry(policy, tmp_path):
    """Frames sent with `pose.position` answer as the Agent given those positions: the route-distance
    STOP counts the measured path, not the forward answers, and turn-when-blocked reads a forward
    move that did not move from them; an episode mixing frames with and without a position is
    refused."""
    import math

    from adageovln.cli import build_parser
    from adageovln.policy.route_distance import RouteDistanceModel

    frames = _frames(n=6, seed=3)
    positions = [[0.0, 0.0, -z] for z in (0.0, 0.1, 0.2, 0.2, 0.3, 0.4)]  # whatever the answers
    RouteDistanceModel({}, math.log(0.3), "path_length", {"geometric_mean_m": 0.3}).save(tmp_path / "distance.json")
    rule = {"stop_threshold": float("inf"), "turn_when_blocked": True}
    agent = Agent(policy, **rule, route_distance=RouteDistanceModel.load(tmp_path / "distance.json"))
    agent.reset(INSTRUCTIONS[0])
    expected = [agent.act(f, position=p) for f, p in zip(frames, positions, strict=True)]
    # 0.3 m measured before the fifth call: it and the sixth STOP, none before
    assert [0 in chunk for chunk in expected] == [False] * 4 + [True] * 2
    assert agent.odometry.path_m == pytest.approx(0.4)
    config = ServerConfig(port=0, torch_threads=1, route_distance_model=str(tmp_path / "distance.json"), **rule)
    with ServerThread(PolicyServer(policy, config, name="tiny-poses")) as server, PolicyClient.connect(server.url) as client:
        client.reset(INSTRUCTIONS[0])
        served = [client.step(f, pose={"position": p}).actions for f, p in zip(frames, positions, strict=True)]
        assert served == expected
        client.reset(INSTRUCTIONS[0])
        client.step(frames[0], pose={"position": positions[0]})
        with pytest.raises(ServerError, match="episode's first frame carried one") as info:
            client.step(frames[1])
        assert info.value.code == "bad_field"
    args = build_parser().parse_args(["serve", "--checkpoint", "ckpt", "--turn-when-blocked"])
    assert args.turn_when_blocked is True
    assert build_parser().parse_args(["serve", "--checkpoint", "ckpt"]).turn_when_blocked is None


def test_a_bad_retention_fails_when_the_server_is_built(policy):
    with pytest.raises(KeyError):
        PolicyServer(policy, ServerConfig(retention="no_such_policy"))


def test_connect_retries_then_names_the_url():
    start = time.monotonic()
    with pytest.raises(ConnectionError, match="after 3 attempts"):
        PolicyClient.connect("ws://127.0.0.1:9", timeout=1, retries=2, retry_delay=0.05)
    assert time.monotonic() - start >= 0.15  # 0.05 + 0.1 of backoff


# ---------------------------------------------------------------------------------------- fuzz
_VALID = [
    pack({"type": "reset", "instruction": INSTRUCTIONS[0], "episode_id": "f"}),
    pack({"type": "step", "image": encode_image(_frames(1)[0], "png"), "timestamp": 1.0}),
    pack({"type": "step", "image": _frames(1, shape=(12, 16, 3))[0]}),
    pack({"type": "reset", "instruction": "go", "intrinsics": {"width": 16, "height": 12, "fx": 1, "fy": 1, "cx": 8, "cy": 6}}),
]
_messages = st.one_of(
    st.binary(max_size=64),
    st.tuples(st.sampled_from(_VALID), st.integers(0, 400)).map(lambda t: t[0][: t[1]]),
    st.tuples(st.sampled_from(_VALID), st.integers(0, 200), st.integers(0, 255)).map(
        lambda t: t[0][: t[1]] + bytes([t[2]]) + t[0][t[1] + 1 :]
    ),
    st.dictionaries(st.sampled_from(["type", "image", "instruction", "intrinsics", "timestamp", "pose", "episode_id"]),
                    st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(), st.text(max_size=8),
                              st.binary(max_size=16), st.sampled_from(["reset", "step", "close"])),
                    max_size=4).map(lambda d: msgpack.packb(d, use_bin_type=True)),
)


def test_fuzzed_messages_never_crash_the_server_or_leak_a_session(running):
    baseline = _wait_for_sessions(running, 0)
    ws = _raw(running.url)
    deadline = time.monotonic() + 15.0  # bounded time, whatever max_examples says
    seen: set[str] = set()

    @settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    @given(batch=st.lists(_messages, min_size=1, max_size=4))
    def throw(batch):
        nonlocal ws
        if time.monotonic() > deadline:
            return
        for data in batch:
            answer = _send(ws, data)
            assert answer["type"] in ("error", "reset_ok", "actions", "closed")
            if answer["type"] == "error":
                assert answer["code"] in ERROR_CODES and answer["code"] != "internal", answer
                seen.add(answer["code"])
            if answer["type"] == "closed":  # a well-formed close ends the connection by design
                ws.close()
                ws = _raw(running.url)

    try:
        throw()
    finally:
        ws.close()
    assert "bad_message" in seen
    assert _wait_for_sessions(running, baseline) == baseline
    assert _healthz(running)["status"] == "ok" and running.server.scheduler.pending == 0
    actions, _, _ = _episode(running.url, INSTRUCTIONS[0], _frames(1))
    assert len(actions) == 1


# ---------------------------------------------------------------------------------------- torch-free
def test_the_client_runs_where_torch_cannot_be_imported(running, policy):
    frames = _frames(2, seed=5)
    expected, _ = _in_process(policy, INSTRUCTIONS[0], frames)
    script = f"""
import sys
sys.modules["torch"] = None  # any import of torch now raises ImportError
import numpy as np
from adageovln_client import PolicyClient
rng = np.random.default_rng(5)
frames = [rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8) for _ in range(2)]
with PolicyClient.connect({running.url!r}, timeout=60) as client:
    client.reset({INSTRUCTIONS[0]!r})
    print([client.step(f).actions for f in frames])
assert "adageovln" not in sys.modules and "torch" not in [m for m in sys.modules if sys.modules[m] is not None]
"""
    env = {**os.environ, "PYTHONPATH": str(CLIENT_SRC)}
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == str(expected)


# ---------------------------------------------------------------------------------------- replay demo
class _StandInWorld:
    """A NavEnv stand-in rendered with numpy (until the built-in world is on main): a floor plane
    whose colours depend on the pose, a goal marker whose column follows its bearing."""

    def __init__(self, max_steps=5):
        self.max_steps = max_steps

    def reset(self, episode):
        self.episode = episode
        self.position = np.array(episode["start"], np.float64)
        self.heading = 0.0
        self.steps, self.stopped = 0, False
        return self._observe()

    def step(self, action):
        if action == 1:
            self.position += 0.25 * np.array([-np.sin(self.heading), -np.cos(self.heading)])
        elif action in (2, 3):
            self.heading += np.radians(15.0) * (1 if action == 2 else -1)
        self.steps += 1
        self.stopped = action == 0
        done = self.stopped or self.steps >= self.max_steps
        distance = float(np.linalg.norm(self.position - np.array(self.episode["goal"])))
        info = {"distance_to_goal": distance}
        if done:
            info["metrics"] = {"success": float(self.stopped and distance < 3.0), "distance_to_goal": distance,
                               "steps": float(self.steps)}
        return self._observe(), done, info

    def _observe(self):
        h, w = 60, 80
        y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
        px, pz = self.position
        rgb = np.stack([np.sin(6 * x + px + self.heading), np.cos(5 * y + pz), np.sin(4 * (x + y) - self.heading)], -1)
        rgb = ((rgb + 1) * 127.5).astype(np.uint8)
        goal = np.array(self.episode["goal"]) - self.position
        bearing = np.arctan2(-goal[0], -goal[1]) - self.heading
        column = int((0.5 - np.sin(bearing) / 2) * (w - 1))
        rgb[:, max(0, column - 2) : column + 3] = (255, 255, 255)
        intrinsics = np.array([[40.0, 0, 40], [0, 40.0, 30], [0, 0, 1]])
        return type("Obs", (), {"rgb": rgb, "intrinsics": intrinsics, "instruction": self.episode["instruction"]})()


def test_replayed_episodes_over_the_server_equal_in_process_evaluation(running, policy):
    from adageovln.evaluation.replay import AgentDriver, ClientDriver, run_episode

    episodes = [
        {"episode_id": "a", "start": [0.0, 0.0], "goal": [0.0, -1.0], "instruction": INSTRUCTIONS[0]},
        {"episode_id": "b", "start": [1.0, 2.0], "goal": [-3.0, -4.0], "instruction": INSTRUCTIONS[1]},
    ]
    env = _StandInWorld()
    with PolicyClient.connect(running.url) as client:
        served = [run_episode(env, e, ClientDriver(client, "png")) for e in episodes]
    in_process = [run_episode(env, e, AgentDriver(Agent(policy))) for e in episodes]
    assert served == in_process
    assert [len(r["actions"]) for r in served] == [len(r["actions"]) for r in in_process]
    assert all(1 <= len(r["actions"]) <= 5 and r["metrics"]["steps"] == len(r["actions"]) for r in served)


def test_the_serve_command_refuses_a_public_address_without_a_key_and_a_missing_checkpoint(tmp_path, monkeypatch,
                                                                                          capsys):
    from adageovln.cli import main

    monkeypatch.delenv("ADAGEOVLN_API_KEY", raising=False)
    (tmp_path / "server.json").write_text('{"max_session": 2}')
    for argv, message in (
        (["--host", "0.0.0.0"], "set an API key"),
        (["--port", "0", "--checkpoint", str(tmp_path / "absent")], "policy checkpoint"),
        (["--config", str(tmp_path / "server.json")], "did you mean 'max_sessions'"),
    ):
        assert main(["serve", "--checkpoint", str(tmp_path), *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith("adageovln serve: error: ") and message in err and err.count("\n") == 1


def test_built_in_world_episodes_served_equal_in_process_evaluation(running, policy):
    """Item 4's demo on the built-in world: SR and every action and metric equal, episode by episode."""
    from adageovln.data.episodes import Episode
    from adageovln.envs.base import CameraConfig, heading_to_quaternion
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.envs.world.generator import house_name
    from adageovln.envs.world.scenes import SceneStore
    from adageovln.evaluation.replay import AgentDriver, ClientDriver, compare

    store = SceneStore()
    scene = house_name("train", 0)
    points = [store.grid(scene, 0.1).cell_center(r, c) for r, c in store.grid(scene, 0.1).free_cells()[::50]]
    episodes = [
        Episode(str(i), str(i), scene, tuple(points[i]), tuple(heading_to_quaternion(0.5 * i)), tuple(points[i + 3]),
                3.0, [tuple(points[i]), tuple(points[i + 3])], INSTRUCTIONS[i])
        for i in range(2)
    ]
    env = WorldEnv(WorldEnvConfig(camera=CameraConfig(width=80, height_px=60), max_steps=5, render_depth=False),
                   store=store)
    try:
        with PolicyClient.connect(running.url) as client:
            result = compare(env, episodes, AgentDriver(Agent(policy)), ClientDriver(client, "png"))
    finally:
        env.close()
    served, local = result["records"]["served"], result["records"]["in_process"]
    assert result["all_actions_equal"] and result["episodes"] == 2
    assert [r["metrics"] for r in served] == [r["metrics"] for r in local]
    assert result["success_rate"]["served"] == result["success_rate"]["in_process"] is not None
    assert all(r["metrics"]["steps"] == len(r["actions"]) >= 1 for r in served)


def test_the_client_names_a_full_server_by_its_error_code(policy):
    with ServerThread(PolicyServer(policy, ServerConfig(port=0, torch_threads=1, max_sessions=1))) as server:
        first = PolicyClient.connect(server.url)
        with pytest.raises(ServerError) as info:
            PolicyClient.connect(server.url)
        assert info.value.code == "too_many_sessions" and "1 sessions" in str(info.value)
        first.close()


def test_a_connection_without_an_episode_is_closed_soon_and_frees_its_slot(policy):
    config = ServerConfig(port=0, torch_threads=1, max_sessions=1, reset_timeout_s=0.3, idle_timeout_s=300)
    with ServerThread(PolicyServer(policy, config)) as server:
        started = time.monotonic()
        ws = _raw(server.url)  # connects, never resets
        answer = unpack(ws.recv(timeout=10))
        assert answer["code"] == "idle_timeout" and "reset" in answer["message"] and time.monotonic() - started < 5
        assert server.server.metadata["limits"]["reset_timeout_s"] == 0.3
        assert _wait_for_sessions(server, 0) == 0
        with PolicyClient.connect(server.url) as client:  # the slot is free again; an episode going is not cut short
            client.reset(INSTRUCTIONS[0])
            time.sleep(0.6)
            assert client.step(_frames(1)[0]).step == 0


def test_image_and_msgpack_errors_say_what_is_wrong():
    from adageovln_client.images import decode_image
    from adageovln_client.protocol import ProtocolError

    with pytest.raises(ProtocolError) as info:
        decode_image({"format": "png", "data": b"\x89PNG garbage"}, 10**6)
    assert "BytesIO" not in str(info.value) and "not a png image" in str(info.value)
    with pytest.raises(ProtocolError) as info:
        unpack(b"\xc1")
    assert str(info.value).startswith("message is not valid msgpack (FormatError: ") and not str(info.value).endswith(": )")


def test_serve_help_says_a_command_line_key_shows_in_ps(capsys):
    from adageovln.cli import main

    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "visible" in text and "`ps`" in text and "ADAGEOVLN_API_KEY" in text


# ---------------------------------------------------------------------------------------- k > 1 actions per call
@pytest.fixture(scope="module")
def chunk_policy(checkpoint):  # after `checkpoint`: one torch thread
    """A dialogue policy answering 2 actions per call, which streams every frame (`Agent.observe`)."""
    torch.manual_seed(1)
    return AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0}, processor={
        "prompt_mode": "dialogue", "window_turns": 2, "num_history": 2, "actions_per_call": 2}).eval()


@pytest.fixture(scope="module")
def chunk_server(chunk_policy):
    with ServerThread(PolicyServer(chunk_policy, ServerConfig(port=0, torch_threads=1), name="chunks")) as server:
        yield server


def _in_process_observing(policy, frames):
    """The Agent over every frame: a call at each k-th, the others observed → (chunks, logits)."""
    agent = Agent(policy)
    agent.reset(INSTRUCTIONS[0])
    k = policy.processor.config.actions_per_call
    chunks = []
    for i, frame in enumerate(frames):
        if i % k:
            agent.observe(frame)
        else:
            chunks.append(agent.act(frame))
    return chunks, [d.first_logits.numpy() for d in agent.decisions]


def test_a_k_action_dialogue_policy_is_served_with_the_frames_between_calls_observed(chunk_server, chunk_policy):
    frames = _frames(9, seed=11)
    expected, logits = _in_process_observing(chunk_policy, frames)
    with PolicyClient.connect(chunk_server.url) as client:
        assert client.metadata["observe_between"] is True and client.metadata["actions_per_call"] == 2
        client.reset(INSTRUCTIONS[0])
        answers = [client.step(f) if i % 2 == 0 else client.observe(f, timestamp=float(i)) for i, f in enumerate(frames)]
    steps, observed = answers[::2], answers[1::2]
    assert [r.actions for r in steps] == expected and all(len(c) == 2 for c in expected)
    assert all(np.allclose(r.action_logits, x, atol=1e-5) for r, x in zip(steps, logits, strict=True))
    assert [r.step for r in steps] == [0, 2, 4, 6, 8]
    assert [o["type"] for o in observed] == ["observed"] * 4 and [o["step"] for o in observed] == [1, 3, 5, 7]
    assert [o["timestamp"] for o in observed] == [1.0, 3.0, 5.0, 7.0] and observed[0]["latency"]["gfm_s"] > 0


def test_frames_out_of_turn_are_refused_and_the_episode_goes_on(chunk_server, chunk_policy, running):
    frames = _frames(3, seed=12)
    expected, _ = _in_process_observing(chunk_policy, frames)
    with PolicyClient.connect(chunk_server.url) as client:
        with pytest.raises(ServerError, match="observe") as refused:
            client.observe(frames[0])  # before reset
        assert refused.value.code == "not_reset"
        client.reset(INSTRUCTIONS[0])
        with pytest.raises(ServerError, match="a call's") as refused:
            client.observe(frames[0])  # frame 0 is a call's
        assert refused.value.code == "out_of_turn"
        first = client.step(frames[0])
        with pytest.raises(ServerError, match="between two calls") as refused:
            client.step(frames[1])  # frame 1 lies between calls
        assert refused.value.code == "out_of_turn"
        client.observe(frames[1])
        assert [first.actions, client.step(frames[2]).actions] == expected
    with PolicyClient.connect(running.url) as client:  # one action per call: nothing lies between calls
        assert client.metadata["observe_between"] is False
        client.reset(INSTRUCTIONS[0])
        client.step(frames[0])
        with pytest.raises(ServerError, match="a call's"):
            client.observe(frames[1])


def test_the_fixed_rate_loop_observes_between_calls_for_a_k_action_policy(chunk_server, chunk_policy):
    from adageovln_client import run_fixed_rate

    frames = _frames(12, seed=13)
    captured = iter(frames)
    executed: list[int] = []
    with PolicyClient.connect(chunk_server.url) as client:
        client.reset(INSTRUCTIONS[0])
        with pytest.raises(ValueError, match="request_ahead=0"):
            run_fixed_rate(client, lambda: frames[0], executed.append, request_ahead=1)
        report = run_fixed_rate(client, lambda: next(captured), executed.append, rate_hz=50.0, max_requests=4)
    used = report.requests + report.observed
    expected, _ = _in_process_observing(chunk_policy, frames[:used])
    flat = [a for chunk in expected for a in chunk]
    flat = flat[: flat.index(0) + 1] if 0 in flat else flat
    assert executed == report.actions == flat
    assert report.observed == len(report.actions) - report.requests  # every action but a chunk's first


def test_replayed_k_action_episodes_over_the_server_equal_in_process(chunk_server, chunk_policy):
    from adageovln.evaluation.replay import AgentDriver, ClientDriver, run_episode

    episode = {"episode_id": "c", "start": [0.5, 0.0], "goal": [2.0, -3.0], "instruction": INSTRUCTIONS[1]}
    env = _StandInWorld(max_steps=7)
    with PolicyClient.connect(chunk_server.url) as client:
        served = run_episode(env, episode, ClientDriver(client, "png"))
    in_process = run_episode(env, episode, AgentDriver(Agent(chunk_policy)))
    assert served == in_process and len(served["actions"]) >= 3  # more than one call, frames observed between
