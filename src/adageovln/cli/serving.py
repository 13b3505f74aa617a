"""Serving commands: the policy server and the served-vs-in-process replay."""

from __future__ import annotations

import argparse

from adageovln.cli.common import Command, add_device, add_threads, json_flag
from adageovln.constants import DEFAULT_CAMERA_PRESET, MAX_STEPS


def _serve_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="a policy folder written by save_pretrained")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (non-loopback needs an API key)")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument(
        "--api-key", default=None,
        help="required key; prefer the ADAGEOVLN_API_KEY environment variable: a key given here is visible to "
             "every user of this machine in `ps`",
    )
    parser.add_argument("--config", default=None, help="a ServerConfig JSON file; flags given here override it")
    parser.add_argument("--retention", default=None, help="retention policy of every session (default: full)")
    parser.add_argument("--retention-kwargs", default=None, help='JSON, e.g. \'{"budgets": 4096}\'')
    parser.add_argument("--stop-threshold", type=float, default=None,
                        help="STOP when P(STOP) reaches this, as `eval --stop-threshold` (default: the argmax)")
    parser.add_argument("--stop-after-forward", type=int, default=None, metavar="N",
                        help="no STOP before N MOVE_FORWARD answers in an episode, as `eval --stop-after-forward` "
                             "(default: 0, off)")
    parser.add_argument("--stop-at-route-distance", default=None, metavar="MODEL.json",
                        help="STOP once the dead-reckoned odometry of the answers reaches the distance this model "
                             "predicts from the instruction, as `eval --stop-at-route-distance` (default: off)")
    parser.add_argument("--route-distance-factor", type=float, default=None,
                        help="with --stop-at-route-distance: STOP at this multiple of the prediction (default 1)")
    parser.add_argument("--stop-in-goal-room", default=None, metavar="WORDS.json",
                        help="STOP once the policy's 'here' head has named the room the instruction names last at the "
                             "last --goal-room-calls calls, as `eval --stop-in-goal-room` (default: off)")
    parser.add_argument("--goal-room-calls", type=int, default=None, help="with --stop-in-goal-room (default 4)")
    parser.add_argument("--goal-room-threshold", type=float, default=None, help="with --stop-in-goal-room (default 0.5)")
    parser.add_argument("--goal-room-after", type=float, default=None,
                        help="with --stop-in-goal-room and --stop-at-route-distance (default 0)")
    parser.add_argument("--stop-at-goal-detector", default=None, metavar="DETECTOR",
                        help="STOP once this goal detector has seen the landmark of the instruction's stop clause at "
                             "the last --detector-calls calls, as `eval --stop-at-goal-detector` (default: off)")
    parser.add_argument("--detector-threshold", type=float, default=None,
                        help="with --stop-at-goal-detector (default 0.5)")
    parser.add_argument("--detector-calls", type=int, default=None, help="with --stop-at-goal-detector (default 2)")
    parser.add_argument("--detector-room", default=None, action=argparse.BooleanOptionalAction,
                        help="with --stop-at-goal-detector: times P(the goal's room type) (default: on)")
    parser.add_argument("--turn-when-blocked", action="store_true", default=None,
                        help="after a forward answer that did not move (measured from the frames' pose.position, "
                             "else an unchanged frame), the next call may not answer MOVE_FORWARD first, as `eval "
                             "--turn-when-blocked` (default: off)")
    parser.add_argument("--max-sessions", type=int, default=None)
    parser.add_argument("--idle-timeout", type=float, default=None, help="seconds without a message")
    add_device(parser, default="cpu", help="torch device of the policy, e.g. cuda:0")
    add_threads(parser, default=None, help="torch CPU threads of each inference worker")
    parser.add_argument("--workers", type=int, default=None,
                        help="inference worker threads (sessions stepping at once; default 1, more for a GPU)")


def _serve_run(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    from pathlib import Path

    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.serving import PolicyServer
    from adageovln.serving.config import check_port_free, server_config

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    config = server_config(args.config, {
        "host": args.host,
        "port": args.port,
        "api_key": args.api_key,
        "retention": args.retention,
        "retention_kwargs": json_flag("--retention-kwargs", args.retention_kwargs) if args.retention_kwargs else None,
        "stop_threshold": args.stop_threshold,
        "stop_after_forward": args.stop_after_forward,
        "route_distance_model": args.stop_at_route_distance,
        "route_distance_factor": args.route_distance_factor,
        "goal_room_words": args.stop_in_goal_room,
        "goal_room_calls": args.goal_room_calls,
        "goal_room_threshold": args.goal_room_threshold,
        "goal_room_after": args.goal_room_after,
        "goal_detector": args.stop_at_goal_detector,
        "goal_detector_threshold": args.detector_threshold,
        "goal_detector_calls": args.detector_calls,
        "goal_detector_room": args.detector_room,
        "turn_when_blocked": args.turn_when_blocked,
        "max_sessions": args.max_sessions,
        "idle_timeout_s": args.idle_timeout,
        "torch_threads": args.threads,
        "workers": args.workers,
    })
    check_port_free(config.host, config.port)  # before the model load, which takes seconds
    policy = AdaGeoVLNPolicy.from_pretrained(args.checkpoint).to(args.device)
    server = PolicyServer(policy, config, name=Path(args.checkpoint).resolve().name)
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0


def _serve_replay_args(parser: argparse.ArgumentParser) -> None:
    from pathlib import Path

    parser.add_argument("--checkpoint", type=Path, required=True, help="the policy the server serves")
    parser.add_argument("--world", type=Path, required=True, help="a folder written by `adageovln world build`")
    parser.add_argument("--dataset", default="r2r", choices=["r2r", "rxr"])
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--limit", type=int, default=10, help="first N episodes of the split")
    parser.add_argument("--camera", default=DEFAULT_CAMERA_PRESET, help="WorldEnv camera preset")
    parser.add_argument("--max-steps", type=int, default=MAX_STEPS, help="actions before an episode times out")
    parser.add_argument("--url", default=None, help="a running `adageovln serve`; default: start one here")
    parser.add_argument("--api-key", default=None)
    parser.add_argument("--format", default="png", choices=["png", "raw", "jpeg"])
    add_threads(parser, default=1, help="torch threads in-process (match `serve --threads`)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/serving_replay.json"))


def _serve_replay_run(args: argparse.Namespace) -> int:
    import json

    import torch
    from adageovln_client import PolicyClient

    from adageovln.evaluation.replay import replay_world
    from adageovln.policy import AdaGeoVLNPolicy
    from adageovln.serving.config import ServerConfig
    from adageovln.serving.server import PolicyServer, ServerThread

    torch.set_num_threads(args.threads)
    policy = AdaGeoVLNPolicy.from_pretrained(args.checkpoint)
    running = None
    url = args.url
    if url is None:
        server = PolicyServer(policy, ServerConfig(port=0, torch_threads=args.threads), name=args.checkpoint.name)
        running = ServerThread(server).__enter__()
        url = running.url
    try:
        with PolicyClient.connect(url, api_key=args.api_key, timeout=120) as client:
            result = replay_world(args.world, policy, client, args.dataset, args.split, args.limit, args.camera,
                                  args.max_steps, args.format)
    finally:
        if running is not None:
            running.__exit__(None, None, None)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"checkpoint": str(args.checkpoint), "split": args.split, **result}, indent=1) + "\n")
    sr = result["success_rate"]
    print(f"{result['episodes']} episodes of {args.dataset} {args.split}: SR in-process {sr['in_process']}, "
          f"served {sr['served']}; every action equal: {result['all_actions_equal']}")
    print(f"wrote {args.out}")
    return 0 if result["all_actions_equal"] and sr["in_process"] == sr["served"] else 1


COMMANDS: list[Command] = [
    ("serve", "serve a policy checkpoint to robots over WebSocket (msgpack)", _serve_args, _serve_run),
    ("serve-replay", "replay world episodes through a policy server and check served = in-process", _serve_replay_args,
     _serve_replay_run),
]
