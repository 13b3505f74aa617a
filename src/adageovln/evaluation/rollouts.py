"""The one episode loop, its actors and the trivial baselines.

Every driver of an env goes through `rollout`: the evaluation runner, the world rollouts and
their baselines (`world_eval`), the stop sweep, the served-vs-in-process replay and trajectory /
DAgger collection (`adageovln.training.collection`).

    obs = env.reset(episode); act = actor(env, episode)
    while not done (and fewer than `max_actions` actions): obs, done, info = env.step(act(obs, info))

`env` follows the NavEnv protocol (`adageovln.envs.base`): observations with `rgb` uint8
[H, W, 3]; `step(action)` → (observation, done, info), info holding `metrics` once done. An actor
is `actor(env, episode) -> act`, built after the reset, and `act(obs, info) -> action id`, called
once per executed action. A policy that answers k actions per call becomes one with `chunked`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adageovln.constants import MOVE_FORWARD, STOP

Act = Callable[[Any, dict], int]  # (observation, last info) -> action id
Actor = Callable[[Any, Any], Act]  # (env, episode) -> act


@dataclass
class Rollout:
    """What one `rollout` did: the executed `actions`, whether the env ended the episode (`done`:
    STOP or its step limit; False when `max_actions` cut it), the env's last `info` ({} before any
    step), the wall time of each `env.step` (`env_seconds`, s) and of the whole episode (`seconds`)."""

    actions: list[int] = field(default_factory=list)
    done: bool = False
    info: dict = field(default_factory=dict)
    env_seconds: list[float] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def metrics(self) -> dict | None:
        """The env's final metrics (None when the episode did not end)."""
        return self.info.get("metrics") if self.done else None


def rollout(env, episode, actor: Actor, *, observe: Callable[[Any, bool], None] | None = None,
            max_actions: int | None = None) -> Rollout:
    """Run `episode` in `env` with `actor` until the env reports done or `max_actions` actions ran.

    `observe(obs, done)` sees every observation: the reset one (after the actor is built, done
    False) and the one after each step."""
    started = time.perf_counter()
    result = Rollout()
    obs = env.reset(episode)
    act = actor(env, episode)
    if observe is not None:
        observe(obs, False)
    while not result.done and (max_actions is None or len(result.actions) < max_actions):
        action = int(act(obs, result.info))
        t0 = time.perf_counter()
        obs, result.done, result.info = env.step(action)
        result.env_seconds.append(time.perf_counter() - t0)
        result.actions.append(action)
        if observe is not None:
            observe(obs, result.done)
    result.seconds = time.perf_counter() - started
    return result


def chunked(call: Callable[[Any], list[int]], name: str = "the policy",
            observe: Callable[[Any], None] | None = None) -> Act:
    """An act function from a policy answering k actions per call (`call(obs) -> [a_1 .. a_k]`):
    the k actions are executed in order before it is called again, and `observe(obs)` sees each
    observation in between (the frames after a call's first k - 1 actions); an empty answer is
    an error."""
    queue: list[int] = []

    def act(obs, info) -> int:
        if not queue:
            queue.extend(call(obs))
            if not queue:
                raise RuntimeError(f"{name} answered no action")
        elif observe is not None:
            observe(obs)
        return queue.pop(0)

    return act


def agent_chunks(agent, call: Callable[[Any], list[int]], name: str) -> Act:
    """`chunked(call)` for an `Agent`: the frames between its calls go to `Agent.observe`, so its
    GFM streams every frame, as training's feature cache does."""
    return chunked(call, name, lambda obs: agent.observe(obs.rgb))


def agent_actor(agent) -> Actor:
    """An `Agent` as an actor: reset on each episode's instruction; the k actions of a call are
    executed before it is called again, the frames between them observed."""
    def make(env, episode):
        agent.reset(episode.instruction_text, {"episode_id": episode.episode_id})
        return agent_chunks(agent, lambda obs: agent.act(obs.rgb), f"the agent (episode {episode.episode_id})")

    return make


def policy_actor(policy, retention: str = "full", retention_kwargs: dict | None = None,
                 stop_threshold: float | None = None) -> Actor:
    """The streaming Agent as an actor; the k actions of a call are executed before it is called again."""
    from adageovln.policy import Agent

    return agent_actor(Agent(policy, retention=retention, retention_kwargs=retention_kwargs, stop_threshold=stop_threshold))


def forward_until_blocked(env, episode):
    """Trivial baseline: MOVE_FORWARD until a step collides, then STOP."""
    def act(obs, info) -> int:
        return STOP if info.get("collisions", {}).get("is_collision") else MOVE_FORWARD

    return act


def random_actor(seed: int = 0, probabilities=(0.05, 0.55, 0.2, 0.2)) -> Actor:
    """Trivial baseline: i.i.d. actions (default: roughly the oracle's action frequencies)."""
    rng = np.random.default_rng(seed)

    def make(env, episode):
        return lambda obs, info: int(rng.choice(4, p=probabilities))

    return make


def run_episodes(env, episodes, actor: Actor) -> list[dict]:
    """Per-episode final metrics (the env's `info["metrics"]`; the env's step limit ends an episode)
    plus episode id and wall time."""
    records = []
    for episode in episodes:
        done = rollout(env, episode, actor)
        records.append({"episode_id": str(episode.episode_id), **done.info["metrics"], "seconds": done.seconds})
    return records
