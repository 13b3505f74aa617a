"""The policy server: WebSocket + msgpack, one streaming Agent per connection.

    server = PolicyServer(AdaGeoVLNPolicy.from_pretrained(folder), ServerConfig(port=8765))
    asyncio.run(server.serve_forever())         # or: with ServerThread(server) as running: ...

Per connection: the server sends `metadata`, then answers each client message with exactly one
message (`reset_ok`, `actions`, `closed` or `error`; see `adageovln_client.protocol`). A bad
message gets an `error` and the session goes on; only `too_many_sessions`, `idle_timeout` and an
oversized message (WebSocket close 1009) end a connection. `GET /healthz` answers JSON.

Threads: the event loop does I/O and validation; images are decoded on a small thread pool;
every model call (Agent creation, reset, act) runs on the inference workers of a
`FairScheduler` (a queue per session, round-robin; `ServerConfig.workers`, default one).
"""

from __future__ import annotations

import asyncio
import hmac
import itertools
import json
import logging
import secrets
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http import HTTPStatus

from adageovln_client.client import API_KEY_HEADER
from adageovln_client.images import IMAGE_FORMATS, decode_image
from adageovln_client.protocol import CLIENT_MESSAGES, PROTOCOL_VERSION, ProtocolError, error_message, pack, unpack
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from adageovln import __version__
from adageovln.constants import ACTION_NAMES
from adageovln.errors import ConfigError
from adageovln.serving.config import ServerConfig
from adageovln.serving.scheduler import FairScheduler
from adageovln.serving.session import Session, parse_reset, parse_step

log = logging.getLogger("adageovln.serving")


class PolicyServer:
    """Serves one loaded `AdaGeoVLNPolicy` to many robots. `name`: shown in metadata (e.g. the
    checkpoint folder's name)."""

    def __init__(self, policy, config: ServerConfig | None = None, name: str = "adageovln") -> None:
        from adageovln.policy import Agent

        self.policy = policy.eval()
        self.config = config or ServerConfig()
        c = self.config
        route_distance = None
        if c.route_distance_model is not None:  # a missing or bad file fails here, at start (one clear error)
            from adageovln.policy.route_distance import RouteDistanceModel

            route_distance = RouteDistanceModel.load(c.route_distance_model)
        goal_room = None
        if c.goal_room_words is not None:  # as the route-distance file: checked at start
            from adageovln.policy.goal_room import GoalRoomRule, GoalRoomWords

            words = GoalRoomWords.load(c.goal_room_words)
            try:
                goal_room = GoalRoomRule(words, c.goal_room_calls, c.goal_room_threshold, c.goal_room_after)
            except ValueError as exc:
                raise ConfigError(f"--goal-room-calls / --goal-room-threshold / --goal-room-after: {exc}") from None
        goal_detector = None
        if c.goal_detector is not None:  # a missing or bad folder fails here, at start
            from adageovln.policy.goal_detector import GoalDetector, GoalDetectorRule

            detector = GoalDetector.load(c.goal_detector)
            try:
                goal_detector = GoalDetectorRule(detector, c.goal_detector_threshold, c.goal_detector_calls,
                                                 c.goal_detector_room)
            except ValueError as exc:
                raise ConfigError(f"--detector-threshold / --detector-calls: {exc}") from None

        def make_agent():
            return Agent(policy, c.retention, c.retention_kwargs, reuse_history=c.reuse_history, decoding=c.decoding,
                         stop_threshold=c.stop_threshold, stop_after_forward=c.stop_after_forward,
                         route_distance=route_distance, route_distance_factor=c.route_distance_factor,
                         turn_when_blocked=c.turn_when_blocked, goal_room=goal_room, goal_detector=goal_detector)

        try:  # a bad retention or decision rule fails here, at start, not in the first session
            make_agent()
        except (KeyError, TypeError, ValueError) as exc:
            text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            raise ConfigError(f"--retention {c.retention!r} / --retention-kwargs {c.retention_kwargs} / --stop-threshold "
                              f"{c.stop_threshold} / --stop-after-forward {c.stop_after_forward} / --route-distance-factor "
                              f"{c.route_distance_factor} / --stop-in-goal-room {c.goal_room_words}: {text}") from None
        self._make_agent = make_agent
        self.sessions: dict[str, Session] = {}
        self.scheduler = FairScheduler(workers=config.workers, initializer=self._init_worker)
        self._decoders = ThreadPoolExecutor(max_workers=2, thread_name_prefix="adageovln-decode")
        self._ids = itertools.count()
        self.port: int | None = None
        pc = policy.processor.config
        pcfg = policy.config
        self.metadata = {
            "type": "metadata",
            "server_version": __version__,
            "protocol_version": PROTOCOL_VERSION,
            "model": {
                "name": name,
                "preset": pcfg.vlm_preset,
                "gfm_preset": pcfg.gfm_preset,
                "fusion_mapping": pcfg.fusion.get("mapping"),
                "dtype": pcfg.dtype,
                "parameters": sum(p.numel() for p in policy.parameters()),
            },
            "action_space": {"type": "discrete", "ids": list(range(len(ACTION_NAMES))), "names": list(ACTION_NAMES)},
            "actions_per_call": pc.actions_per_call,
            # k > 1: the frames between calls are streamed too ("observe"), as in training
            "observe_between": pc.actions_per_call > 1,
            # what the model looks at; frames of any size up to max_image_pixels are resized to it
            "image_size": list(pc.image_size),
            "gfm_image_size": list(pc.gfm_image_size),
            "image_formats": list(IMAGE_FORMATS),
            "retention": c.retention,
            "limits": {
                "max_message_bytes": c.max_message_bytes,
                "max_image_pixels": c.max_image_pixels,
                "max_sessions": c.max_sessions,
                "idle_timeout_s": c.idle_timeout_s,
                "reset_timeout_s": c.reset_timeout_s,
                "max_episode_steps": c.max_episode_steps,
                "max_instruction_chars": c.max_instruction_chars,
            },
            "auth": c.api_key is not None,
        }

    # ------------------------------------------------------------------ lifecycle
    def _init_worker(self) -> None:
        if self.config.torch_threads is not None:
            import torch

            torch.set_num_threads(self.config.torch_threads)

    async def serve_forever(self, started: threading.Event | None = None, stop: asyncio.Event | None = None) -> None:
        c = self.config
        async with serve(
            self._handle,
            c.host,
            c.port,
            process_request=self._process_request,
            compression=None,  # no permessage-deflate: max_message_bytes is what arrives
            max_size=c.max_message_bytes,
            max_queue=4,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving on ws://%s:%d (%s)", c.host, self.port, self.metadata["model"]["name"])
            if started is not None:
                started.set()
            await (stop.wait() if stop is not None else asyncio.Future())

    def close(self) -> None:
        self.scheduler.close()
        self._decoders.shutdown(wait=True)

    # ------------------------------------------------------------------ HTTP
    def _process_request(self, connection: ServerConnection, request):
        if request.path.split("?")[0] == "/healthz":
            body = {
                "status": "ok",
                "server_version": __version__,
                "model": self.metadata["model"]["name"],
                "sessions": len(self.sessions),
                "max_sessions": self.config.max_sessions,
                "queued_steps": self.scheduler.pending,
            }
            response = connection.respond(HTTPStatus.OK, json.dumps(body) + "\n")
            del response.headers["Content-Type"]  # a multi-dict: replace, do not add
            response.headers["Content-Type"] = "application/json"
            return response
        key = self.config.api_key
        if key is not None:
            given = request.headers.get(API_KEY_HEADER) or ""
            bearer = request.headers.get("Authorization") or ""
            if bearer.startswith("Bearer "):
                given = given or bearer[len("Bearer ") :]
            if not hmac.compare_digest(given.encode(), key.encode()):
                return connection.respond(
                    HTTPStatus.UNAUTHORIZED, f"missing or wrong API key: send it in the {API_KEY_HEADER} header\n"
                )
        return None

    # ------------------------------------------------------------------ WebSocket
    async def _handle(self, ws: ServerConnection) -> None:
        if len(self.sessions) >= self.config.max_sessions:
            text = f"the server already serves {self.config.max_sessions} sessions; retry later"
            await ws.send(pack(error_message("too_many_sessions", text)))
            await ws.close(1013, "too many sessions")
            return
        session_id = f"{next(self._ids)}-{secrets.token_hex(4)}"
        session = Session(session_id, self._make_agent)
        self.sessions[session_id] = session
        try:
            await ws.send(pack({**self.metadata, "session_id": session_id}))
            while True:
                waiting = session.instruction is None  # no episode going: the slot is held unused
                timeout = min(self.config.reset_timeout_s, self.config.idle_timeout_s) if waiting else self.config.idle_timeout_s
                try:
                    data = await asyncio.wait_for(ws.recv(), timeout)
                except asyncio.TimeoutError:  # TimeoutError itself from Python 3.11 on
                    what = "without a successful reset" if waiting else "without a message"
                    text = f"{timeout} s {what}; the session is closed (send reset soon after connecting)"
                    await ws.send(pack(error_message("idle_timeout", text)))
                    await ws.close(1000, "idle timeout")
                    return
                received = time.perf_counter()
                reply = await self._answer(session, data, received)
                await ws.send(pack(reply))
                if reply["type"] == "closed":
                    await ws.close(1000, "session closed by the client")
                    return
        except ConnectionClosed:
            pass
        finally:
            self.scheduler.drop(session_id)
            self.sessions.pop(session_id, None)

    async def _answer(self, session: Session, data, received: float) -> dict:
        request = None
        try:
            message = unpack(data)
            request = message["type"]
            if request not in CLIENT_MESSAGES:
                raise ProtocolError("unknown_type", f"unknown message type {request!r}; use one of {CLIENT_MESSAGES}")
            if request == "reset":
                return await self._reset(session, message)
            if request == "step":
                return await self._step(session, message, received)
            if request == "observe":
                return await self._observe(session, message, received)
            return {"type": "closed", "steps": session.steps}
        except ProtocolError as exc:
            return error_message(exc.code, str(exc), request)
        except Exception as exc:  # a bug here must not end the session or the server
            log.exception("unexpected error in session %s", session.session_id)
            return error_message("internal", f"{type(exc).__name__}: {exc}", request)

    async def _reset(self, session: Session, message: dict) -> dict:
        reset = parse_reset(message, self.config)
        try:
            await asyncio.wrap_future(self.scheduler.submit(session.session_id, lambda: session.reset(reset)))
        except ValueError as exc:
            raise ProtocolError("bad_field", f"reset rejected: {exc}") from None
        except Exception as exc:
            log.exception("reset failed in session %s", session.session_id)
            raise ProtocolError("internal", f"reset failed ({type(exc).__name__}: {exc}); try again") from None
        return {"type": "reset_ok", "session_id": session.session_id, "episode_id": session.episode_id, "step": 0}

    async def _step(self, session: Session, message: dict, received: float) -> dict:
        step, rgb, decode_s = await self._frame(session, message, "step")
        if session.steps >= self.config.max_episode_steps:
            raise ProtocolError(
                "episode_limit", f"the episode reached {self.config.max_episode_steps} steps; send reset to start anew"
            )
        result = await self._infer(session, "step", lambda: session.act(rgb, step.position))
        out = result.value
        latency = {
            "decode_s": decode_s,
            "queue_s": result.queue_s,
            "gfm_s": out.pop("gfm_s"),
            "retention_s": out.pop("retention_s"),
            "vlm_s": out.pop("vlm_s"),
            "inference_s": result.run_s,
            "server_s": time.perf_counter() - received,
        }
        return {"type": "actions", **out, "latency": latency, "timestamp": step.timestamp}

    async def _observe(self, session: Session, message: dict, received: float) -> dict:
        frame, rgb, decode_s = await self._frame(session, message, "observe")
        result = await self._infer(session, "observe", lambda: session.observe(rgb, frame.position))
        out = result.value
        latency = {"decode_s": decode_s, "queue_s": result.queue_s, "gfm_s": out.pop("gfm_s"),
                   "retention_s": out.pop("retention_s"), "server_s": time.perf_counter() - received}
        return {"type": "observed", **out, "latency": latency, "timestamp": frame.timestamp}

    async def _frame(self, session: Session, message: dict, request: str):
        """(the parsed request, its decoded frame `uint8 [H, W, 3]`, decode seconds) of a `step`
        or `observe`, once the session is in an episode and expects that request now."""
        parsed = parse_step(message)
        if session.instruction is None:
            raise ProtocolError("not_reset", f'send "reset" with the instruction before the first "{request}"')
        session.check_turn(request)
        loop = asyncio.get_running_loop()
        start = time.perf_counter()
        rgb = await loop.run_in_executor(self._decoders, decode_image, parsed.image, self.config.max_image_pixels)
        decode_s = time.perf_counter() - start
        session.check_frame(rgb)
        session.check_position(parsed.position)
        return parsed, rgb, decode_s

    async def _infer(self, session: Session, request: str, job):
        """Run `job` on the session's inference worker; a failure ends the episode (reset it)."""
        try:
            return await asyncio.wrap_future(self.scheduler.submit(session.session_id, job))
        except Exception as exc:
            log.exception("%s failed in session %s", request, session.session_id)
            session.instruction = None
            raise ProtocolError("internal", f"{request} failed ({type(exc).__name__}: {exc}); reset the episode") from None


class ServerThread:
    """Run a PolicyServer on its own event loop in a background thread (tests, benchmarks, demos).

        with ServerThread(server) as running:
            PolicyClient.connect(running.url)
    """

    def __init__(self, server: PolicyServer, start_timeout: float = 60.0) -> None:
        self.server = server
        self._start_timeout = start_timeout
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.server.config.host}:{self.server.port}"

    def __enter__(self) -> ServerThread:
        started = threading.Event()

        def run() -> None:
            self._loop = asyncio.new_event_loop()
            self._stop = asyncio.Event()
            try:
                self._loop.run_until_complete(self.server.serve_forever(started, self._stop))
            except BaseException as exc:  # reported by __enter__
                self._error = exc
                started.set()
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=run, name="adageovln-server", daemon=True)
        self._thread.start()
        if not started.wait(self._start_timeout) or self._error is not None:
            raise RuntimeError(f"the server did not start: {self._error!r}")
        return self

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join()
        self.server.close()
