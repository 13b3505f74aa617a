"""Demo: replay navigation episodes through the policy server and check that served = in-process.

Each episode runs twice in any `NavEnv` (the built-in world by default): once with an in-process
`Agent`, once through a `PolicyClient` session over a WebSocket; both drivers execute the k
actions of each call until the episode ends. The report gives SR (and every other metric the env
reports, aggregated by `adageovln.evaluation.metrics.aggregate`) for both, and whether every
action of every episode was the same.

    adageovln serve --checkpoint runs/small --threads 1 &                 # the server (loopback)
    python -m adageovln.serving.replay --checkpoint runs/small --world data/world \\
        --split val_unseen --limit 20 --url ws://127.0.0.1:8765

Without `--url` the server is started inside this process (still over loopback). Exact equality
needs the same torch thread count on both sides (`--threads` here and for `serve`) and a lossless
image format (png or raw).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from adageovln.constants import DEFAULT_CAMERA_PRESET, MAX_STEPS


def camera_intrinsics(matrix, height: int, width: int) -> dict:
    """float [3, 3] pinhole matrix (pixels) and the frame size → the `reset` message's intrinsics."""
    k = np.asarray(matrix, dtype=np.float64)
    return {"width": int(width), "height": int(height), "fx": float(k[0, 0]), "fy": float(k[1, 1]),
            "cx": float(k[0, 2]), "cy": float(k[1, 2])}


class AgentDriver:
    """The in-process reference: an `Agent` called directly."""

    def __init__(self, agent) -> None:
        self.agent = agent

    def reset(self, instruction: str, episode_id: str, intrinsics: dict) -> None:
        self.agent.reset(instruction, {"episode_id": episode_id, "intrinsics": intrinsics})

    def act(self, rgb: np.ndarray) -> list[int]:
        return self.agent.act(rgb)


class ClientDriver:
    """The same episode through a server session; `image_format` png or raw keeps it exact."""

    def __init__(self, client, image_format: str = "png") -> None:
        self.client = client
        self.image_format = image_format

    def reset(self, instruction: str, episode_id: str, intrinsics: dict) -> None:
        self.client.reset(instruction, episode_id=episode_id, intrinsics=intrinsics)

    def act(self, rgb: np.ndarray) -> list[int]:
        return self.client.step(rgb, image_format=self.image_format).actions


def run_episode(env, episode, driver) -> dict[str, Any]:
    """One episode: `env.reset(episode)`, then the driver's actions (k per call) until done.

    `env` follows the NavEnv protocol: observations with `rgb` uint8 [H, W, 3], `intrinsics`
    float [3, 3] and `instruction`; `step(a)` → (observation, done, info with `metrics` when done).
    """
    obs = env.reset(episode)
    episode_id = str(getattr(episode, "episode_id", episode))
    h, w = obs.rgb.shape[:2]
    driver.reset(obs.instruction, episode_id, camera_intrinsics(obs.intrinsics, h, w))
    actions: list[int] = []
    done, info = False, {}
    while not done:
        chunk = driver.act(obs.rgb)
        if not chunk:
            raise RuntimeError(f"episode {episode_id}: the policy answered no action")
        for action in chunk:
            obs, done, info = env.step(action)
            actions.append(int(action))
            if done:
                break
    return {"episode_id": episode_id, "actions": actions, "metrics": dict(info["metrics"])}


def compare(env, episodes, in_process, served) -> dict[str, Any]:
    """Every episode with both drivers (in-process first); per-episode records and aggregates."""
    from adageovln.evaluation.metrics import aggregate

    records = {"in_process": [], "served": []}
    for episode in episodes:
        for name, driver in (("in_process", in_process), ("served", served)):
            start = time.perf_counter()
            record = run_episode(env, episode, driver)
            record["seconds"] = time.perf_counter() - start
            records[name].append(record)
    summary = {name: aggregate([r["metrics"] for r in rows]) for name, rows in records.items()}
    same = [a["actions"] == b["actions"] for a, b in zip(records["in_process"], records["served"])]
    return {
        "episodes": len(records["served"]),
        "success_rate": {name: summary[name]["mean"].get("success") for name in records},
        "same_actions_per_episode": same,
        "all_actions_equal": all(same),
        "summary": summary,
        "records": records,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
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
    parser.add_argument("--threads", type=int, default=1, help="torch threads in-process (match `serve --threads`)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/serving_replay.json"))
    args = parser.parse_args(argv)

    import torch
    from adageovln_client import PolicyClient

    from adageovln.data import load_episodes
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.policy import AdaGeoVLNPolicy, Agent
    from adageovln.serving.config import ServerConfig
    from adageovln.serving.server import PolicyServer, ServerThread

    torch.set_num_threads(args.threads)
    episodes = load_episodes(args.world, args.dataset, args.split)[: args.limit]
    env = WorldEnv(WorldEnvConfig(camera_preset=args.camera, max_steps=args.max_steps), scenes_dir=args.world / "scenes")
    policy = AdaGeoVLNPolicy.from_pretrained(args.checkpoint)
    running = None
    url = args.url
    if url is None:
        server = PolicyServer(policy, ServerConfig(port=0, torch_threads=args.threads), name=args.checkpoint.name)
        running = ServerThread(server).__enter__()
        url = running.url
    try:
        with PolicyClient.connect(url, api_key=args.api_key, timeout=120) as client:
            result = compare(env, episodes, AgentDriver(Agent(policy)), ClientDriver(client, args.format))
    finally:
        env.close()
        if running is not None:
            running.__exit__(None, None, None)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"checkpoint": str(args.checkpoint), "split": args.split, **result}, indent=1) + "\n")
    sr = result["success_rate"]
    print(f"{result['episodes']} episodes of {args.dataset} {args.split}: SR in-process {sr['in_process']}, "
          f"served {sr['served']}; every action equal: {result['all_actions_equal']}")
    print(f"wrote {args.out}")
    return 0 if result["all_actions_equal"] and sr["in_process"] == sr["served"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
