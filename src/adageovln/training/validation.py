"""Agent-loop validation in the built-in world, baselines, and trajectory collection there.

`evaluate_in_world` runs an actor through episodes of a world dataset (`adageovln world build`
output) and aggregates the world's own VLN-CE metrics (`adageovln.evaluation.metrics`: SR = success,
SPL, NE = distance_to_goal, OS = oracle_success, nDTW against the split's gt). Actors:
`policy_actor` (the streaming `Agent`; its k actions per call are executed in order),
`forward_until_blocked` and `random_actor` (trivial baselines). Everything here imports the world
lazily, so the training package does not need it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from adageovln.constants import DEFAULT_CAMERA_PRESET, MAX_STEPS

Actor = Callable[[object, object], Callable[[object, dict], int]]  # (env, episode) -> act(obs, info) -> action


def world_env(root: str | Path, dataset: str = "r2r", split: str = "val_unseen", camera_preset: str = DEFAULT_CAMERA_PRESET,
              with_gt: bool = True, render_depth: bool = True, max_steps: int = MAX_STEPS):
    """(WorldEnv over the saved houses of `root`, episodes of (dataset, split))."""
    from adageovln.data.episodes import find_episode_file, find_gt_file, load_episodes, load_gt
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig

    root = Path(root)
    episodes = load_episodes(root, dataset, split)
    gt = None
    if with_gt:
        gt_file = find_gt_file(find_episode_file(root, dataset, split))
        gt = load_gt(gt_file) if gt_file.exists() else None
    env = WorldEnv(WorldEnvConfig(camera_preset=camera_preset, render_depth=render_depth, max_steps=max_steps),
                   scenes_dir=root / "scenes", gt=gt)
    return env, episodes


def policy_actor(policy, retention: str = "full", retention_kwargs: dict | None = None,
                 stop_threshold: float | None = None) -> Actor:
    """The streaming Agent as an actor; the k actions of a call are executed before it is called again."""
    from adageovln.policy import Agent

    return agent_actor(Agent(policy, retention=retention, retention_kwargs=retention_kwargs, stop_threshold=stop_threshold))


def agent_actor(agent) -> Actor:
    """An `Agent` as an actor: reset on each episode's instruction; the k actions of a call are
    executed before it is called again."""
    def make(env, episode):
        agent.reset(episode.instruction_text, {"episode_id": episode.episode_id})
        queue: list[int] = []

        def act(obs, info) -> int:
            if not queue:
                queue.extend(agent.act(obs.rgb))
            return queue.pop(0)

        return act

    return make


def forward_until_blocked(env, episode):
    """Trivial baseline: MOVE_FORWARD until a step collides, then STOP."""
    def act(obs, info) -> int:
        return 0 if info.get("collisions", {}).get("is_collision") else 1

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
        started = time.perf_counter()
        obs = env.reset(episode)
        act = actor(env, episode)
        done, info = False, {}
        while not done:
            obs, done, info = env.step(act(obs, info))
        records.append({"episode_id": str(episode.episode_id), **info["metrics"], "seconds": time.perf_counter() - started})
    return records


def summarize(records: list[dict]) -> dict[str, float]:
    """SR, SPL, NE, OS, nDTW (paper's reporting: NE in metres, the rest ×100) over finite values."""
    from adageovln.evaluation.metrics import aggregate

    agg = aggregate(records)
    mean = agg["mean"]

    def pct(key):
        return None if mean.get(key) is None else 100.0 * mean[key]

    return {"episodes": agg["episodes"], "SR": pct("success"), "SPL": pct("spl"), "NE": mean.get("distance_to_goal"),
            "OS": pct("oracle_success"), "nDTW": pct("ndtw"), "steps": mean.get("steps"),
            "non_finite": {k: v for k, v in agg["non_finite"].items() if v}}


def evaluate_in_world(root, actor: Actor, split: str = "val_unseen", num: int | None = None, dataset: str = "r2r",
                      out: str | Path | None = None, max_steps: int = MAX_STEPS, resume: bool = False) -> dict:
    """Summary over `num` episodes spread evenly over the split (all by default: index i·len/num);
    per-episode records are appended to `out` (jsonl) as they finish when given. `max_steps`: the
    episode step limit (500 = the VLN-CE protocol; lower only for quick periodic validation).

    An `out` that already holds records is an error unless `resume`: then its episodes are not
    run again and the summary covers them too. Resuming is up to the caller to keep the actor and
    `max_steps` the same; records of episodes outside this selection are an error.
    """
    from adageovln.evaluation.results import append_record, read_records, repair_tail
    from adageovln.evaluation.runner import spread_evenly

    done: dict[str, dict] = {}
    if out is not None:  # checked before the env is built, so a wrong --out fails at once
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        done = {str(r["episode_id"]): r for r in read_records(out)}
        if done and not resume:
            raise FileExistsError(f"{out} already holds {len(done)} episode records; pass --resume to go on "
                                  f"with it or choose another --out")
        repair_tail(out)
    env, episodes = world_env(root, dataset, split, render_depth=False, max_steps=max_steps)
    try:
        episodes = spread_evenly(episodes, num)
        stray = sorted(set(done) - {str(e.episode_id) for e in episodes})
        if stray:
            raise ValueError(f"{out} holds episodes {stray[:5]} that this selection (--split {split}, --num {num}) "
                             f"does not contain; resume with the flags that wrote it")
        records = []
        for episode in episodes:
            if str(episode.episode_id) in done:
                records.append(done[str(episode.episode_id)])
                continue
            rec = run_episodes(env, [episode], actor)[0]
            records.append(rec)
            if out is not None:
                append_record(out, rec)
    finally:
        env.close()
    return summarize(records)


def world_validator(root, split: str = "val_unseen", num: int = 4, retention: str = "full", max_steps: int = 150) -> Callable:
    """Periodic SFT validation: the current policy's agent loop on `num` episodes → SR, SPL, ...
    (episodes capped at `max_steps` actions to bound its cost; not the 500-step protocol)."""
    def validate(policy) -> dict[str, float]:
        summary = evaluate_in_world(root, policy_actor(policy, retention), split, num, max_steps=max_steps)
        return {k: v for k, v in summary.items() if isinstance(v, (int, float)) and v is not None}

    return validate


def collect_in_world(root, dataset: str, split: str, out, mode: str = "oracle", policy: str | None = None,
                     beta: float = 0.0, with_geometry: bool = False, limit: int | None = None, image_format: str = "png",
                     camera_preset: str = DEFAULT_CAMERA_PRESET, seed: int = 0, paths: tuple[int, int | None] | None = None,
                     one_per_path: bool = False, stop_radius: float = 0.25, features: str | None = None,
                     max_actions: int = 498, learner_stop_threshold: float | None = None):
    """Collect trajectories of a world split (see `adageovln.data.collection`); `paths` and
    `one_per_path` choose the episodes (`select_paths`); `stop_radius`: where the oracle teacher
    answers STOP (`world_teacher`). `features` (dagger): a feature cache folder that receives the
    learner's GFM features of every driven frame as they are computed (full retention, the
    `cache-features` default), so the trajectories need no second GFM pass. `max_actions`: the
    per-trajectory action cap (498: StreamVLN's). `learner_stop_threshold` (dagger): the learner
    Agent's `stop_threshold` (None: the argmax; `math.inf`: it never stops, so its trajectories run to
    `max_actions` and the teacher also labels the states after what would have been a false STOP)."""
    import functools

    from adageovln.data.collection import collect_dagger, collect_gt_replay, collect_oracle, select_paths, world_teacher
    from adageovln.data.trajectories import TrajectoryWriter

    if stop_radius <= 0:
        raise ValueError(f"stop_radius must be > 0 m, got {stop_radius}")
    if max_actions < 1:
        raise ValueError(f"max_actions must be >= 1, got {max_actions}")
    if learner_stop_threshold is not None and mode != "dagger":
        raise ValueError(f"learner_stop_threshold is the DAgger learner's STOP rule: it needs --mode dagger, got {mode!r}")
    if features is not None and mode != "dagger":
        raise ValueError(f"features are saved while the learner drives: --features needs --mode dagger, got {mode!r}")
    teacher = functools.partial(world_teacher, stop_radius=stop_radius)
    env, episodes = world_env(root, dataset, split, camera_preset, render_depth=with_geometry)
    episodes = select_paths(episodes, paths, one_per_path)
    writer = TrajectoryWriter(out, image_format=image_format, flush_every=10)
    try:
        if mode == "oracle":
            return collect_oracle(env, episodes, writer, teacher, with_geometry=with_geometry, limit=limit,
                                  max_actions=max_actions)
        if mode == "gt":
            return collect_gt_replay(env, episodes, env.gt, writer, with_geometry=with_geometry, limit=limit,
                                     max_actions=max_actions)
        if mode == "dagger":
            if policy is None:
                raise ValueError("--mode dagger needs --policy (the learner checkpoint)")
            from adageovln.policy import AdaGeoVLNPolicy, Agent

            agent = Agent(AdaGeoVLNPolicy.from_pretrained(policy), stop_threshold=learner_stop_threshold)
            actor = agent_actor(agent)

            def learner(env_, episode):
                act = actor(env_, episode)
                return lambda obs: act(obs, {})

            saver = None if features is None else _feature_saver(agent, features, beta)
            try:
                return collect_dagger(env, episodes, writer, learner, teacher, beta=beta, seed=seed,
                                      with_geometry=with_geometry, limit=limit, max_actions=max_actions,
                                      on_written=saver)
            finally:
                if saver is not None:
                    saver.writer.flush()
        raise ValueError(f"mode must be 'oracle', 'gt' or 'dagger', got {mode!r}")
    finally:
        env.close()


class _FeatureSaver:
    """`on_written` of DAgger collection: stores the Agent's GFM features of the trajectory it just drove."""

    def __init__(self, agent, writer) -> None:
        self.agent = agent
        self.writer = writer

    def __call__(self, trajectory_id: str, frames: int) -> None:
        seen = self.agent.features
        if len(seen) != frames:
            raise RuntimeError(f"trajectory {trajectory_id}: the agent streamed {len(seen)} of its {frames} frames")
        self.writer.add(trajectory_id, {f"g{d}": torch.stack([f[d] for f in seen]) for d in self.agent.fusion_depths})


def _feature_saver(agent, folder: str, beta: float) -> _FeatureSaver:
    """A `_FeatureSaver` into cache `folder`: the agent must stream every frame (`beta` 0, one
    action per call) with full retention, so that its features are those `cache-features` computes."""
    from adageovln.training.feature_cache import FeatureCacheConfig, FeatureCacheWriter, gfm_fingerprint

    k = agent.processor.config.actions_per_call
    if beta != 0 or k != 1:
        raise ValueError(f"--features needs the learner to stream every frame (--beta 0 and actions_per_call 1, got "
                         f"beta {beta} and k {k}); collect without it and run cache-features on the trajectories")
    if not agent.fusion_depths:
        raise ValueError("--features: this policy reads no GFM features (fusion mapping 'none'); there is nothing to save")
    config = FeatureCacheConfig(depths=agent.fusion_depths, retention="full",
                                image_size=agent.processor.config.gfm_image_size)
    return _FeatureSaver(agent, FeatureCacheWriter(folder, config, gfm_fingerprint(agent.policy.gfm)))
