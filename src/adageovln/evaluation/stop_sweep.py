"""Tune the Agent's `stop_threshold` from one rollout per episode in which STOP is ruled out.

With a threshold t the agent answers STOP exactly at the first call whose P(STOP) reaches t, and
before it the best of the other actions: what the agent with `stop_threshold=inf` (never STOP)
does. So one such rollout, recording per call P(STOP) and the geodesic distance to the goal at
the position where a STOP would be executed, scores every threshold exactly:

- `stop_curves(env, episodes, agent)` → one record per episode: `p_stop [calls]`, `distance
  [calls]` (m, before the call's actions), `final_distance` (after the last action), `goal_radius`.
  `world_stop_curves` runs them on a built-in world split.
- `score_thresholds(records, thresholds)` → per threshold: SR (the first crossing lies within the
  goal radius, strictly), NE (distance there, else the final one), how many stopped, mean calls.

Tune on one split (val_seen), report on another (val_unseen).
"""

from __future__ import annotations

import math
from typing import Any

from adageovln.constants import MAX_STEPS

DEFAULT_THRESHOLDS = (0.02, 0.05, 0.08, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def stop_curves(env, episodes: list, agent) -> list[dict[str, Any]]:
    """Rollouts of `agent` with STOP ruled out (its `stop_threshold` must be inf) recording P(STOP)
    per call."""
    from adageovln.evaluation.rollouts import agent_actor, run_episodes
    from adageovln.policy.agent import stop_probability

    if agent.stop_threshold != math.inf:
        raise ValueError("stop_curves needs an agent that never stops (Agent(..., stop_threshold=math.inf)), "
                         f"got stop_threshold={agent.stop_threshold}")
    drive = agent_actor(agent)
    curves: list[dict[str, Any]] = []

    def recording(env_, episode):
        act = drive(env_, episode)
        curve = {"episode_id": str(episode.episode_id), "p_stop": [], "distance": [], "goal_radius": float(episode.goal_radius)}
        curves.append(curve)

        def step(obs, info) -> int:
            calls = len(agent.decisions)
            action = act(obs, info)
            if len(agent.decisions) > calls:  # a new call: where a threshold STOP would be executed
                curve["p_stop"].append(stop_probability(agent.processor, agent.decisions[-1].first_logits))
                curve["distance"].append(float(env_.distance_to_goal()))
            return action

        return step

    for curve, record in zip(curves, run_episodes(env, episodes, recording), strict=True):
        curve["final_distance"] = float(record["distance_to_goal"])
    return curves


def world_stop_curves(policy, root, dataset: str = "r2r", split: str = "val_seen", num: int | None = None,
                      retention: str = "full", max_steps: int = MAX_STEPS) -> list[dict[str, Any]]:
    """`stop_curves` of `policy`'s never-stopping Agent on `num` episodes spread evenly over a
    world split (`adageovln world build` output at `root`)."""
    from adageovln.evaluation.runner import spread_evenly
    from adageovln.evaluation.world_eval import world_env
    from adageovln.policy import Agent

    agent = Agent(policy, retention=retention, stop_threshold=math.inf)
    env, episodes = world_env(root, dataset, split, render_depth=False, max_steps=max_steps)
    try:
        return stop_curves(env, spread_evenly(episodes, num), agent)
    finally:
        env.close()


def score_thresholds(records: list[dict[str, Any]], thresholds=DEFAULT_THRESHOLDS) -> list[dict[str, Any]]:
    """SR / NE / stops / mean calls of each threshold (percent for SR; NE over finite distances,
    with the count of non-finite ones)."""
    if not records:
        raise ValueError("score_thresholds needs at least one stop_curves record")
    rows = []
    for threshold in thresholds:
        successes = stops = calls = non_finite = 0
        distances = []
        for r in records:
            hit = next((i for i, p in enumerate(r["p_stop"]) if p >= threshold), None)
            stopped = hit is not None
            d = r["distance"][hit] if hit is not None else r["final_distance"]
            successes += stopped and d < r["goal_radius"]
            stops += stopped
            calls += hit + 1 if hit is not None else len(r["p_stop"])
            if math.isfinite(d):
                distances.append(d)
            else:
                non_finite += 1
        n = len(records)
        rows.append({"threshold": threshold, "SR": 100.0 * successes / n,
                     "NE": sum(distances) / len(distances) if distances else None, "NE_non_finite": non_finite,
                     "stopped": stops, "episodes": n, "mean_calls": calls / n})
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| stop threshold | SR | NE | stopped | mean calls |", "|---|---|---|---|---|"]
    for r in rows:
        ne = "n/a" if r["NE"] is None else f"{r['NE']:.2f}" + (f" ({r['NE_non_finite']} inf)" if r["NE_non_finite"] else "")
        lines.append(f"| {r['threshold']:g} | {r['SR']:.1f} | {ne} | {r['stopped']}/{r['episodes']} | {r['mean_calls']:.1f} |")
    return "\n".join(lines)
