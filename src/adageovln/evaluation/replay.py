"""Demo: replay navigation episodes through the policy server and check that served = in-process.

Each episode runs twice in any `NavEnv` (the built-in world by default): once with an in-process
`Agent`, once through a `PolicyClient` session over a WebSocket; both drivers execute the k
actions of each call until the episode ends. The report gives SR (and every other metric the env
reports, aggregated by `adageovln.evaluation.metrics.aggregate`) for both, and whether every
action of every episode was the same.

    adageovln serve --checkpoint runs/small --threads 1 &                 # the server (loopback)
    adageovln serve-replay --checkpoint runs/small --world data/world \\
        --split val_unseen --limit 20 --url ws://127.0.0.1:8765

Without `--url` the server is started inside this process (still over loopback). Exact equality
needs the same torch thread count on both sides (`--threads` here and for `serve`) and a lossless
image format (png or raw).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from adageovln.constants import DEFAULT_CAMERA_PRESET, MAX_STEPS
from adageovln.evaluation.rollouts import chunked, rollout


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

    def observe(self, rgb: np.ndarray) -> None:
        self.agent.observe(rgb)


class ClientDriver:
    """The same episode through a server session; `image_format` png or raw keeps it exact."""

    def __init__(self, client, image_format: str = "png") -> None:
        self.client = client
        self.image_format = image_format

    def reset(self, instruction: str, episode_id: str, intrinsics: dict) -> None:
        self.client.reset(instruction, episode_id=episode_id, intrinsics=intrinsics)

    def act(self, rgb: np.ndarray) -> list[int]:
        return self.client.step(rgb, image_format=self.image_format).actions

    def observe(self, rgb: np.ndarray) -> None:
        self.client.observe(rgb, image_format=self.image_format)


def run_episode(env, episode, driver) -> dict[str, Any]:
    """One episode through `rollout`: `env.reset(episode)`, then the driver's actions (k per call,
    the frames between calls observed) until done; the driver is reset on the first observation's
    instruction and intrinsics.

    `env` follows the NavEnv protocol: observations with `rgb` uint8 [H, W, 3], `intrinsics`
    float [3, 3] and `instruction`; `step(a)` → (observation, done, info with `metrics` when done).
    """
    episode_id = str(getattr(episode, "episode_id", episode))

    def actor(env_, episode_):
        started = False

        def call(obs) -> list[int]:
            nonlocal started
            if not started:
                h, w = obs.rgb.shape[:2]
                driver.reset(obs.instruction, episode_id, camera_intrinsics(obs.intrinsics, h, w))
                started = True
            return driver.act(obs.rgb)

        return chunked(call, f"episode {episode_id}: the policy", lambda obs: driver.observe(obs.rgb))

    done = rollout(env, episode, actor)
    return {"episode_id": episode_id, "actions": done.actions, "metrics": dict(done.info["metrics"])}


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


def replay_world(world, policy, client, dataset: str = "r2r", split: str = "val_unseen", limit: int = 10,
                 camera: str = DEFAULT_CAMERA_PRESET, max_steps: int = MAX_STEPS, image_format: str = "png") -> dict[str, Any]:
    """`compare` on the first `limit` episodes of (dataset, split) of a built world (`adageovln
    world build` output at `world`): `policy`'s in-process Agent against `client`, a `PolicyClient`
    connected to a server of the same policy."""
    from pathlib import Path

    from adageovln.data import load_episodes
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig
    from adageovln.policy import Agent

    episodes = load_episodes(world, dataset, split)[:limit]
    env = WorldEnv(WorldEnvConfig(camera_preset=camera, max_steps=max_steps), scenes_dir=Path(world) / "scenes")
    try:
        return compare(env, episodes, AgentDriver(Agent(policy)), ClientDriver(client, image_format))
    finally:
        env.close()
