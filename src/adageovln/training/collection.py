"""Collecting training trajectories in an environment: oracle demonstrations, gt replays and DAgger.

Every collector drives a `NavEnv` through the one episode loop (`adageovln.evaluation.rollouts`)
and writes through a `TrajectoryWriter`, one trajectory per reference path: episodes that share
(scene, trajectory_id), i.e. the same path with different instructions, become one trajectory
whose `instructions` lists all of them (StreamVLN's layout), so each path is rendered once.

- `collect_oracle`: the teacher drives and labels (expert demonstrations).
- `collect_gt_replay`: the gt file's actions are replayed (R2R-CE / RxR-CE gt on any simulator).
- `collect_dagger`: the learner drives (with probability 1 − β at each step, the teacher with β),
  the teacher labels every visited state (DAgger). `actions` then holds the teacher's labels (as
  StreamVLN's DAgger data does), the executed actions are kept under `executed_actions`. A
  streaming learner (`AgentLearner`) is told the teacher's steps: it sees every frame, and its
  dialogue shows the action that ran, as a DAgger window trains it.

A teacher is a callable `teacher(env, episode) -> label_fn`, `label_fn() -> action id` for the
env's current state; `world_teacher` is the built-in world's reference-path follower,
`world_explorer` its explorer (looks through doorways for the route's next room); `WORLD_TEACHERS`
names both.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
import torch

from adageovln.constants import DEFAULT_CAMERA_PRESET, STOP
from adageovln.data.episodes import group_by_path, select_paths
from adageovln.data.trajectories import FrameCameras, TrajectoryWriter
from adageovln.envs.base import quaternion_to_heading
from adageovln.evaluation.rollouts import Actor, agent_actor, rollout
from adageovln.evaluation.world_eval import world_env

Teacher = Callable[[object, object], Callable[[], int]]


def world_teacher(env, episode, stop_radius: float = 0.25) -> Callable[[], int]:
    """The built-in world's oracle for `episode`, queried at the env's current pose: the greedy
    geodesic follower (`adageovln.envs.world.oracle.PathFollower`) of the episode's gt route (the
    build's oracle positions, when the env holds the split's gt) or else of its reference path.
    It answers STOP within `stop_radius` m of the route's end (0.25: habitat's follower; success
    allows the goal radius, 3 m, so a larger one labels STOP where a policy may stop)."""
    from adageovln.envs.world.oracle import PathFollower
    from adageovln.envs.world.subgoals import route_waypoints

    agent = env.config.agent
    follower = PathFollower(env.grid, route_waypoints(env, episode), agent.forward_step, agent.turn_angle_deg,
                            goal_radius=stop_radius, allow_sliding=agent.allow_sliding)
    return lambda: follower.act(env.position, env.heading)


def world_explorer(env, episode, stop_radius: float = 0.25) -> Callable[[], int]:
    """The built-in world's explorer teacher for `episode` (`adageovln.envs.world.explorer.
    DoorExplorer` on the route `world_teacher` follows): it finds the route's next room by looking
    through the doorways of the room it stands in, nearest first, so its labels depend only on what
    the agent could have seen. STOP within `stop_radius` m of the goal, as `world_teacher`. Query it
    at every state of the episode in order: it remembers the rooms seen."""
    from adageovln.envs.world.explorer import DoorExplorer

    explorer = DoorExplorer.for_episode(env, episode, goal_radius=stop_radius)
    return lambda: explorer.act(env.position, env.heading)


WORLD_TEACHERS: dict[str, Teacher] = {"route": world_teacher, "explorer": world_explorer}


@dataclass
class CollectionStats:
    written: int = 0
    skipped_existing: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
    frames: int = 0

    def drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1


@dataclass
class _Recording:
    rgb: list
    depth: list
    intrinsics: list
    extrinsics: list
    labels: list
    executed: list
    poses: list = field(default_factory=list)
    route: dict | None = None  # the built-in world's per-frame sub-goal targets (`route_targets`)
    success: bool | None = None


def _observe(rec: _Recording, obs, with_geometry: bool) -> None:
    rec.rgb.append(obs.rgb)
    rec.poses.append([*(round(float(v), 4) for v in obs.position), round(quaternion_to_heading(obs.rotation), 5)])
    if with_geometry:
        rec.depth.append(obs.depth)
        rec.intrinsics.append(obs.intrinsics)
        rec.extrinsics.append(obs.camera_from_world_opencv())


def _run(env, episode, teacher: Teacher, make_driver, max_actions: int, with_geometry: bool) -> _Recording:
    """Step one episode (`rollout`): at each state record the frame and the teacher's label,
    execute `drive_fn(label, obs, info)` (`make_driver(env, episode)`, built after the reset); stops when
    the env ends the episode (STOP executed, step limit) or after `max_actions` actions."""
    rec = _Recording([], [], [], [], [], [])

    def actor(env_, ep):
        label_fn = teacher(env_, ep)
        drive_fn = make_driver(env_, ep)

        def act(obs, info) -> int:
            _observe(rec, obs, with_geometry)
            label = int(label_fn())
            rec.labels.append(label)
            return int(drive_fn(label, obs, info))

        return act

    done = rollout(env, episode, actor, max_actions=max_actions)
    rec.executed = done.actions
    if getattr(env, "house", None) is not None:  # the built-in world: where the route goes next, per frame
        from adageovln.envs.world.subgoals import route_targets

        rec.route = route_targets(env, episode, rec.poses)
    metrics = done.metrics
    rec.success = bool(metrics.get("success")) if metrics else None
    return rec


def _write(writer: TrajectoryWriter, tid: str, group: list, rec: _Recording, with_geometry: bool, extra: dict) -> None:
    # frames 0..T; actions[0] = -1, actions[i] = the label at frame i-1 (StreamVLN layout); the label
    # of frame T is STOP by that layout, otherwise (DAgger cut off early) it is kept as `final_label`
    actions = [-1, *rec.labels[:-1]]
    if rec.labels[-1] != STOP:
        extra = {**extra, "final_label": rec.labels[-1]}
    cameras = FrameCameras(np.stack(rec.intrinsics), np.stack(rec.extrinsics)) if with_geometry else None
    extra = {**extra, "poses": rec.poses}
    if rec.route is not None:
        extra.update(rec.route)
    writer.add(tid, [ep.instruction_text for ep in group], actions, rec.rgb, rec.depth if with_geometry else None,
               cameras, extra={"episode_ids": [str(ep.episode_id) for ep in group], "scene_id": group[0].scene_id, **extra})


def collect_oracle(
    env,
    episodes: Iterable,
    writer: TrajectoryWriter,
    teacher: Teacher = world_teacher,
    *,
    with_geometry: bool = True,
    max_actions: int = 498,
    limit: int | None = None,
    progress: bool = True,
) -> CollectionStats:
    """Expert trajectories: the teacher drives; dropped when it does not end with STOP within
    `max_actions` actions (StreamVLN skips episodes with more than 498 actions)."""
    return _collect(env, episodes, writer, teacher, None, 1.0, None, with_geometry, max_actions, limit, progress, "oracle")


def collect_gt_replay(
    env,
    episodes: Iterable,
    gt: dict,
    writer: TrajectoryWriter,
    *,
    with_geometry: bool = True,
    max_actions: int = 498,
    limit: int | None = None,
    progress: bool = True,
) -> CollectionStats:
    """Trajectories from a gt file (`{episode_id: GroundTruth}`): its actions are replayed in `env`."""

    def replay(env_, episode):
        record = gt.get(str(episode.episode_id))
        if record is None:
            raise KeyError(f"episode {episode.episode_id} has no gt record; pass the split's _gt.json.gz")
        actions = iter(list(record.actions))
        return lambda: next(actions, STOP)

    return _collect(env, episodes, writer, replay, None, 1.0, None, with_geometry, max_actions, limit, progress, "gt")


def collect_dagger(
    env,
    episodes: Iterable,
    writer: TrajectoryWriter,
    learner: Actor,
    teacher: Teacher = world_teacher,
    *,
    beta: float = 0.0,
    seed: int = 0,
    with_geometry: bool = False,
    max_actions: int = 498,
    limit: int | None = None,
    progress: bool = True,
    on_written: Callable[[str, int], None] | None = None,
) -> CollectionStats:
    """DAgger: the learner drives (the teacher with probability `beta` per step), the teacher labels.

    `learner`: an `AgentLearner` (a streaming `Agent`, told each step the teacher drove), or any
    actor of the episode loop (`adageovln.evaluation.rollouts`), which then skips those steps.
    One trajectory per episode (each has its own instruction).
    `on_written(trajectory_id, frames)` runs after each trajectory is written (e.g. to store the
    learner's GFM features of its frames)."""
    return _collect(env, episodes, writer, teacher, learner, beta, seed, with_geometry, max_actions, limit, progress,
                    "dagger", on_written)


def _collect(env, episodes, writer, teacher, learner, beta, seed, with_geometry, max_actions, limit, progress, kind,
             on_written=None):
    stats = CollectionStats()
    if learner is None:
        groups = list(group_by_path(episodes).items())
    else:
        groups = [(f"{key}_dagger_{ep.episode_id}", [ep]) for key, group in group_by_path(episodes).items() for ep in group]
    if limit is not None:
        groups = groups[:limit]
    rng = np.random.default_rng(seed)
    bar = _progress(len(groups), progress, kind)
    for tid, group in groups:
        bar.update(1)
        if writer.has(tid):
            stats.skipped_existing += 1
            continue
        if learner is None:
            rec = _run(env, group[0], teacher, lambda env_, ep: lambda label, obs, info: label, max_actions,
                       with_geometry)
        else:
            def make_driver(env_, ep):
                act = learner(env_, ep)
                if not isinstance(learner, AgentLearner):  # a plain actor does not see the teacher's steps
                    return lambda label, obs, info: label if rng.random() < beta else act(obs, info)
                return lambda label, obs, info: act(obs, info, label if rng.random() < beta else None)

            rec = _run(env, group[0], teacher, make_driver, max_actions, with_geometry)
        if learner is None and (not rec.executed or rec.executed[-1] != STOP):
            stats.drop(f"no STOP within {max_actions} actions")
            continue
        extra = {"collector": kind}
        if learner is not None:
            extra.update({"executed_actions": rec.executed, "beta": beta, "success": rec.success})
        _write(writer, tid, group, rec, with_geometry, extra)
        if on_written is not None:
            on_written(tid, len(rec.rgb))
        stats.written += 1
        stats.frames += len(rec.rgb)
    bar.close()
    writer.flush()
    return stats


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=f"collect {desc}", unit="traj")


def collect_in_world(root, dataset: str, split: str, out, mode: str = "oracle", policy: str | None = None,
                     beta: float = 0.0, with_geometry: bool = False, limit: int | None = None, image_format: str = "png",
                     camera_preset: str = DEFAULT_CAMERA_PRESET, seed: int = 0, paths: tuple[int, int | None] | None = None,
                     one_per_path: bool = False, stop_radius: float = 0.25, features: str | None = None,
                     max_actions: int = 498, learner_stop_threshold: float | None = None,
                     learner_stop_after_forward: int = 0, learner_turn_when_blocked: bool = False,
                     teacher: str = "route"):
    """Collect trajectories of a world split (see the collectors above); `paths` and
    `one_per_path` choose the episodes (`select_paths`); `stop_radius`: where the oracle teacher
    answers STOP (`world_teacher`). `features` (dagger): a feature cache folder that receives the
    learner's GFM features of every driven frame as they are computed (full retention, the
    `cache-features` default), so the trajectories need no second GFM pass. `max_actions`: the
    per-trajectory action cap (498: StreamVLN's). `learner_stop_threshold` (dagger): the learner
    Agent's `stop_threshold` (None: the argmax; `math.inf`: it never stops, so its trajectories run to
    `max_actions` and the teacher also labels the states after what would have been a false STOP);
    `learner_stop_after_forward`, `learner_turn_when_blocked` (dagger): its other two decision rules
    (the Agent's `stop_after_forward`, `turn_when_blocked`; 0 / False: off), so the round visits the
    states an agent with those rules reaches. `teacher`: a key of `WORLD_TEACHERS` (oracle and
    dagger: who labels, and in oracle mode drives)."""
    if stop_radius <= 0:
        raise ValueError(f"stop_radius must be > 0 m, got {stop_radius}")
    if max_actions < 1:
        raise ValueError(f"max_actions must be >= 1, got {max_actions}")
    rules = {"learner_stop_threshold": learner_stop_threshold is not None,
             "learner_stop_after_forward": learner_stop_after_forward != 0,
             "learner_turn_when_blocked": learner_turn_when_blocked}
    for name, on in rules.items():
        if on and mode != "dagger":
            raise ValueError(f"{name} is a rule of the DAgger learner: it needs --mode dagger, got {mode!r}")
    if features is not None and mode != "dagger":
        raise ValueError(f"features are saved while the learner drives: --features needs --mode dagger, got {mode!r}")
    if teacher not in WORLD_TEACHERS:
        raise ValueError(f"teacher must be one of {sorted(WORLD_TEACHERS)}, got {teacher!r}")
    if teacher != "route" and mode == "gt":
        raise ValueError(f"--mode gt replays the gt actions: it has no teacher, got --teacher {teacher}")
    label = functools.partial(WORLD_TEACHERS[teacher], stop_radius=stop_radius)
    env, episodes = world_env(root, dataset, split, camera_preset, render_depth=with_geometry)
    episodes = select_paths(episodes, paths, one_per_path)
    writer = TrajectoryWriter(out, image_format=image_format, flush_every=10)
    try:
        if mode == "oracle":
            return collect_oracle(env, episodes, writer, label, with_geometry=with_geometry, limit=limit,
                                  max_actions=max_actions)
        if mode == "gt":
            return collect_gt_replay(env, episodes, env.gt, writer, with_geometry=with_geometry, limit=limit,
                                     max_actions=max_actions)
        if mode == "dagger":
            if policy is None:
                raise ValueError("--mode dagger needs --policy (the learner checkpoint)")
            from adageovln.policy import AdaGeoVLNPolicy, Agent

            agent = Agent(AdaGeoVLNPolicy.from_pretrained(policy), stop_threshold=learner_stop_threshold,
                          stop_after_forward=learner_stop_after_forward, turn_when_blocked=learner_turn_when_blocked)
            k = agent.processor.config.actions_per_call
            if beta > 0 and k != 1:
                raise ValueError(f"--beta {beta}: a learner answering {k} actions per call cannot be told the teacher's "
                                 "single steps; collect with --beta 0, or with a policy of one action per call")
            learner = AgentLearner(agent) if k == 1 else agent_actor(agent)
            saver = None if features is None else _feature_saver(agent, features)
            if saver is not None:  # a kill between the two writers' flushes: drive those trajectories again
                writer.discard([e.id for e in writer.entries if e.id not in saver.writer])
            try:
                return collect_dagger(env, episodes, writer, learner, label, beta=beta, seed=seed,
                                      with_geometry=with_geometry, limit=limit, max_actions=max_actions,
                                      on_written=saver)
            finally:
                if saver is not None:
                    saver.writer.flush()
        raise ValueError(f"mode must be 'oracle', 'gt' or 'dagger', got {mode!r}")
    finally:  # an interrupted collection keeps every trajectory it finished (the features are flushed above)
        writer.flush()
        env.close()


class AgentLearner:
    """A streaming `Agent` (one action per call) as DAgger's learner: per episode it is reset on
    the instruction and gives `act(obs, info, executed)`, its own action when `executed` is None,
    else it streams the frame and shows `executed` (the teacher's label that runs) as its answer
    (`Agent.act(rgb, executed=...)`)."""

    def __init__(self, agent) -> None:
        if agent.processor.config.actions_per_call != 1:
            raise ValueError("AgentLearner needs a policy of one action per call; use agent_actor for k > 1")
        self.agent = agent

    def __call__(self, env, episode):
        self.agent.reset(episode.instruction_text, {"episode_id": episode.episode_id})

        def act(obs, info, executed: int | None = None) -> int:
            return self.agent.act(obs.rgb, None if executed is None else [int(executed)])[0]

        return act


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


def _feature_saver(agent, folder: str) -> _FeatureSaver:
    """A `_FeatureSaver` into cache `folder`: the agent streams every frame (the teacher's steps it
    is told, and with k > 1 actions per call the frames between its calls, `Agent.observe`) with
    full retention, so that its features are those `cache-features` computes."""
    from adageovln.training.feature_cache import FeatureCacheConfig, FeatureCacheWriter, gfm_fingerprint

    if not agent.fusion_depths:
        raise ValueError("--features: this policy reads no GFM features (fusion mapping 'none'); there is nothing to save")
    config = FeatureCacheConfig(depths=agent.fusion_depths, retention="full",
                                image_size=agent.processor.config.gfm_image_size)
    return _FeatureSaver(agent, FeatureCacheWriter(folder, config, gfm_fingerprint(agent.policy.gfm)))
