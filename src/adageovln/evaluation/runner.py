"""The evaluation runner: one checkpoint on one split, episode by episode, sharded and resumable.

`run_eval(config)`:
1. plans the episodes: `num_episodes` of the split (`episode_selection`), grouped by scene (scenes
   sorted), and of that scene-grouped plan `episodes[rank::world]` (balanced); rank and world
   come from torchrun's RANK / WORLD_SIZE (1 process without them). No collective is used, so a
   slow or dead rank never blocks the others.
2. skips the episodes any rank file of the run folder already holds (`resume`), after checking that
   the folder's config has the same hash.
   With `instruction` = `other_path` each episode reads another path's instruction (a language
   control, `evaluation.instructions`); its record names the donor (`instruction_from`).
3. runs each episode: env.reset → agent.reset(instruction) → agent.act(rgb) gives k actions which
   are executed one per env.step until the env reports done (STOP, or `max_steps` = failure). A
   STOP is forced only with `force_stop_at`, and the record says so. Each episode is seeded from
   (seed, episode_id), so its result does not depend on the rank or on what ran before.
4. appends the episode's record to its rank file as soon as it ends (see `results`).
5. marks the rank done; the rank that finds every rank done merges (`results.merge_run`).
"""

from __future__ import annotations

import json
import os
import platform
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from adageovln.checkpoints import checkpoint_digest
from adageovln.config import closest_key_error, read_json
from adageovln.constants import DEFAULT_CAMERA_PRESET, STOP
from adageovln.data.episodes import group_by_path, select_paths
from adageovln.errors import CheckpointError, ConfigError, DatasetError, RunFolderError
from adageovln.evaluation.config import EPISODE_SELECTIONS, EvalConfig
from adageovln.evaluation.instructions import with_instructions
from adageovln.evaluation.memory_probes import MemoryProbe, device_description
from adageovln.evaluation.results import (
    append_record,
    done_file,
    merge_run,
    rank_file,
    repair_tail,
    run_records,
    write_json,
)
from adageovln.evaluation.rollouts import agent_chunks, rollout

THUMBNAIL_WIDTH = 112


@dataclass(frozen=True)
class Shard:
    rank: int = 0
    world: int = 1

    @classmethod
    def from_env(cls) -> Shard:
        """torchrun's RANK / WORLD_SIZE (a single process without them)."""
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
        if world < 1 or not 0 <= rank < world:
            raise ConfigError(f"RANK={rank} / WORLD_SIZE={world}: need 0 <= RANK < WORLD_SIZE")
        return cls(rank, world)


def spread_evenly(items: list, num: int | None) -> list:
    """`num` items at indices i·len/num (i = 0..num-1), in order; all when `num` is None or >= len."""
    if num is None or num >= len(items):
        return list(items)
    return [items[i * len(items) // num] for i in range(num)]


def _by_scene(episodes: list) -> dict[str, list]:
    by_scene: dict[str, list] = {}
    for ep in episodes:
        by_scene.setdefault(ep.scene_id, []).append(ep)
    return by_scene


def spread_over_scenes(episodes: list, num: int | None) -> list:
    """`num` episodes with every scene's share as equal as can be (the first `num mod scenes`
    scenes, sorted, take one more; a scene with fewer gives all it has and the rest go to the
    others), each share spread evenly over its scene's episodes in file order; scenes sorted."""
    if num is None or num >= len(episodes):
        return list(episodes)
    scenes = _by_scene(episodes)
    names = sorted(scenes)
    quota = dict.fromkeys(names, 0)
    left = num
    while left > 0:
        open_scenes = [n for n in names if quota[n] < len(scenes[n])]
        for n in open_scenes[:left]:
            quota[n] += 1
        left -= min(left, len(open_scenes))
    return [ep for n in names for ep in spread_evenly(scenes[n], quota[n])]


def plan_episodes(episodes: list, num_episodes: int | None, selection: str = "spread") -> list:
    """The run's episodes in evaluation order, grouped by scene (scenes sorted, file order inside a
    scene). `selection` picks `num_episodes` of the file: `spread` evenly over it (a split lists
    each path's instructions next to each other, so this covers the most paths), `houses` evenly
    over its scenes and then over each scene (`spread_over_scenes`), or the `first` ones."""
    if selection not in EPISODE_SELECTIONS:
        raise ConfigError(f"episode selection must be one of {EPISODE_SELECTIONS}, got {selection!r}")
    if selection == "spread":
        chosen = spread_evenly(episodes, num_episodes)
    elif selection == "houses":
        chosen = spread_over_scenes(episodes, num_episodes)
    else:
        chosen = episodes[:num_episodes]
    by_scene = _by_scene(chosen)
    return [ep for scene in sorted(by_scene) for ep in by_scene[scene]]


def shard_episodes(planned: list, shard: Shard) -> list:
    """The scene-grouped plan's episodes rank::world: every rank visits the scenes in plan order
    and the ranks' counts differ by at most one. (StreamVLN takes rank::world within each scene,
    which gives rank 0 one episode more per scene whose count the world size does not divide:
    6 against 4 for 10 episodes in 4 houses on 2 ranks.)"""
    return list(planned[shard.rank :: shard.world])


def episode_seed(seed: int, episode_id: str) -> int:
    return (seed * 1_000_003 + zlib.crc32(str(episode_id).encode())) % (2**31)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} requested but CUDA is not available; use --device cpu")
    return device


def package_versions(backend: str) -> dict[str, str | None]:
    from adageovln.info import package_version

    names = ["adageovln", "torch", "transformers", "numpy", "safetensors", "moderngl", "fastdtw"]
    if backend == "habitat":
        names += ["habitat-sim", "habitat-lab"]
    return {"python": platform.python_version(), **{n: package_version(n) for n in names}}


# ---------------------------------------------------------------------------------------- setup
def check_checkpoint(config: EvalConfig) -> None:
    """A clear error if the checkpoint folder is missing or damaged (its configs, and the header of
    each weights file), its fusion is not `config.fusion`, or `config.window_turns` is set for a
    checkpoint without dialogue windows. Loads no weights."""
    from adageovln.checkpoints import check_safetensors
    from adageovln.policy.config import PolicyConfig
    from adageovln.policy.modeling import GFM_FOLDER, MODEL_FILE
    from adageovln.policy.processor import PROCESSOR_CONFIG, ProcessorConfig

    folder = config.checkpoint_folder()
    policy = PolicyConfig.load(folder)
    processor = ProcessorConfig.from_dict(
        read_json(folder / PROCESSOR_CONFIG, "the ProcessorConfig JSON object", CheckpointError), str(folder / PROCESSOR_CONFIG))
    if config.window_turns is not None and processor.prompt_mode != "dialogue":
        raise ConfigError(f"--window-turns {config.window_turns} changes dialogue windows, but checkpoint {folder} uses "
                          f"prompt_mode {processor.prompt_mode!r}: drop --window-turns or pass a dialogue checkpoint")
    check_safetensors(folder / MODEL_FILE)
    if policy.gfm_included:
        check_safetensors(folder / GFM_FOLDER / "model.safetensors")
    mapping = policy.fusion_config.mapping
    if config.fusion is not None and mapping != config.fusion:
        raise CheckpointError(
            f"checkpoint {folder} was trained with fusion {mapping!r}, but --fusion {config.fusion!r} was asked; "
            f"a fusion variant is its own checkpoint: pass the checkpoint trained with {config.fusion!r}"
        )


def check_retention(config: EvalConfig) -> None:
    """A ConfigError naming the flag if the retention name, the budget or the budget profile is
    unknown (the policy itself, which some retentions read, is not needed)."""
    from adageovln.memory import RETENTION_POLICIES
    from adageovln.memory.budgets import BUILTIN_PROFILES, REFERENCE_TOKENS_PER_FRAME, BudgetProfile, total_budget

    if config.retention not in RETENTION_POLICIES:
        raise closest_key_error("--retention", config.retention, RETENTION_POLICIES, "retention policy")
    try:
        if config.budget is not None:
            total_budget(config.budget, REFERENCE_TOKENS_PER_FRAME)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"--budget: {exc.args[0]}") from None
    profile = config.budget_profile
    if profile is not None and profile not in BUILTIN_PROFILES:
        if not Path(profile).is_file():
            raise ConfigError(f"--budget-profile: {profile!r} is neither one of {list(BUILTIN_PROFILES)} nor a file; "
                              "pass a profile written by `adageovln calibrate-budget`")
        try:
            BudgetProfile.load(profile)
        except (KeyError, ValueError) as exc:
            raise ConfigError(f"--budget-profile: {exc.args[0]}") from None


def check_inputs(config: EvalConfig) -> list:
    """Validate everything a run reads before its folder is written (checkpoint, retention and
    budget, episodes; for the world also that each planned episode's start and goal are navigable,
    for habitat that habitat is installed) and return the planned episodes (before sharding)."""
    check_checkpoint(config)
    check_retention(config)
    route_distance_model(config)
    goal_room_rule(config)
    goal_detector_rule(config)
    if config.backend == "world":
        split, episodes = _world_split(config)
    else:
        from adageovln.envs.habitat import habitat_split, require_habitat

        require_habitat()
        episodes = habitat_split(config)[1]
    chosen = episodes if config.paths is None else select_paths(episodes, config.paths)  # no range: file order kept
    if episodes and not chosen:
        raise DatasetError(f"split {config.dataset}/{config.split} has {len(group_by_path(episodes))} reference paths, none "
                           f"in --paths {config.paths[0]}:{config.paths[1] or ''}; pick a range inside it")
    planned = with_instructions(plan_episodes(chosen, config.num_episodes, config.episode_selection), episodes,
                                config.instruction)
    if config.backend == "world":
        from adageovln.envs.world.env import WorldEnv, WorldEnvConfig

        checker = WorldEnv(WorldEnvConfig(render_rgb=False, render_depth=False), scenes_dir=split.scenes_dir)
        for episode in planned:
            checker.check_episode(episode)
    if not planned:
        raise DatasetError(f"split {config.dataset}/{config.split} has no episodes; pick another --split or --data-dir")
    return planned


def route_distance_model(config: EvalConfig):
    """The `RouteDistanceModel` of `config.route_distance_model` (None when the rule is off); one
    clear error when the file is missing or is not such a model."""
    if config.route_distance_model is None:
        return None
    from adageovln.policy.route_distance import RouteDistanceModel

    return RouteDistanceModel.load(config.route_distance_model)


def goal_detector_rule(config: EvalConfig):
    """The `GoalDetectorRule` of `config.goal_detector*` (None when the rule is off); one clear
    error when the folder is missing or holds no goal detector."""
    if config.goal_detector is None:
        return None
    from adageovln.policy.goal_detector import GoalDetector, GoalDetectorRule

    return GoalDetectorRule(GoalDetector.load(config.goal_detector), config.goal_detector_threshold,
                            config.goal_detector_calls, config.goal_detector_room)


def goal_room_rule(config: EvalConfig):
    """The `GoalRoomRule` of `config.goal_room_*` (None when the rule is off); one clear error when
    the words file is missing or is not such a file."""
    if config.goal_room_words is None:
        return None
    from adageovln.policy.goal_room import GoalRoomRule, GoalRoomWords

    return GoalRoomRule(GoalRoomWords.load(config.goal_room_words), config.goal_room_calls,
                        config.goal_room_threshold, config.goal_room_after)


def load_policy(config: EvalConfig, device: torch.device):
    """The checkpoint's policy on `device`, after `check_checkpoint`, with `config.window_turns`
    applied (and `room_oracle` checked against it)."""
    from adageovln.policy import AdaGeoVLNPolicy

    check_checkpoint(config)
    policy = AdaGeoVLNPolicy.from_pretrained(config.checkpoint_folder()).to(device).eval()
    if config.window_turns is not None:
        policy.use_window_turns(config.window_turns)
    if config.room_oracle and not policy.processor.room_hints:
        raise ConfigError("--room-oracle tells a policy with room hints where it stands, but this checkpoint writes "
                          "none: train one with --room-hints, or evaluate without --room-oracle")
    return policy


def tokens_per_frame(policy) -> int:
    """GFM tokens per frame: special tokens + the patch grid of the processor's GFM image size."""
    gfm = policy.gfm.config
    h, w = policy.processor.config.gfm_image_size
    return gfm.num_special_tokens + (h // gfm.patch_size) * (w // gfm.patch_size)


def retention_kwargs(config: EvalConfig) -> dict[str, Any]:
    kwargs: dict[str, Any] = {}
    if config.budget is not None:
        kwargs["budgets"] = config.budget
    if config.budget_profile is not None:
        kwargs["budget_profile"] = config.budget_profile
    return kwargs


def budget_scaling(agent, policy) -> dict[str, Any]:
    """How the configured budget maps onto this GFM (see `adageovln.memory.budgets`); a policy
    without fusion keeps no GFM memory, so nothing maps (`retention` None)."""
    from adageovln.memory.budgets import REFERENCE_TOKENS_PER_FRAME

    retention = agent.retention
    if retention is None:
        return {"retention": None}
    p = tokens_per_frame(policy)
    layers = policy.gfm.config.depth
    out: dict[str, Any] = {"retention": retention.name, "tokens_per_frame": p, "layers": layers,
                           "reference_tokens_per_frame": REFERENCE_TOKENS_PER_FRAME}
    spec = getattr(retention, "budget_spec", None)
    if spec is not None:
        resolved = spec.resolve(p, layers)
        budget = spec.budgets if isinstance(spec.budgets, (str, int)) else "explicit"
        out.update(budget=budget, total_layer_tokens=resolved.total, per_layer=list(resolved.per_layer),
                   profile=resolved.profile, frame_layers=resolved.total / p,
                   rule=f"B_total = floor(preset * {p} / {REFERENCE_TOKENS_PER_FRAME}) for a preset, an int as given")
    if hasattr(retention, "start_frames"):
        out.update(start_frames=retention.start_frames, recent_frames=retention.recent_frames)
    return out


def _world_split(config: EvalConfig):
    """(WorldSplit, episodes) of a world run (the split is built on first use)."""
    from adageovln.data.episodes import load_episodes
    from adageovln.evaluation.world_data import ensure_world_split

    split = ensure_world_split(config.dataset, config.split, config.data_dir, progress=config.progress)
    return split, load_episodes(split.episode_file, config.dataset, config.split)


def make_env(config: EvalConfig):
    """(env, episodes, env facts) for the configured backend and split."""
    from adageovln.data.episodes import load_gt

    if config.backend == "world":
        from adageovln.envs.world.env import WorldEnv, WorldEnvConfig

        split, episodes = _world_split(config)
        gt = load_gt(split.gt_file) if split.gt_file.is_file() else None
        camera = config.camera_preset or DEFAULT_CAMERA_PRESET
        env = WorldEnv(WorldEnvConfig(camera_preset=camera, max_steps=config.max_steps,
                                      render_depth=False), scenes_dir=split.scenes_dir, gt=gt)
        facts = {"backend": "world", "episode_file": str(split.episode_file), "scenes_dir": str(split.scenes_dir),
                 "camera_preset": camera, "grid_resolution": env.config.grid_resolution,
                 "success_distance": env.config.success_distance}
        return env, episodes, facts
    from adageovln.envs.habitat import make_habitat_env

    return make_habitat_env(config)


# ---------------------------------------------------------------------------------------- episode
def frames_held(memory, frames: int) -> list[float]:
    """Per frame 0..frames-1, the fraction of its tokens the GFM-KV memory holds, over every global
    layer and head (1 = all of them, 0 = evicted everywhere)."""
    if memory is None:
        return [0.0] * frames
    counts = torch.zeros(frames, dtype=torch.float64)
    heads = 0
    for layer in memory.layers:
        ids = layer.ids
        heads = max(heads, ids.shape[0])
        if ids.numel():
            counts += torch.bincount(memory.layout.frame_of(ids).reshape(-1).cpu(), minlength=frames)[:frames].double()
    denom = max(heads, 1) * len(memory.layers) * memory.layout.tokens_per_frame
    return [round(float(v), 4) for v in (counts / denom)]


def run_episode(env, agent, episode, config: EvalConfig, probe: MemoryProbe, views_dir: Path | None,
                rank: int) -> dict[str, Any]:
    """Run one episode to its end (`rollout`) and return its record (see `results`)."""
    from adageovln.envs.base import quaternion_to_heading

    torch.manual_seed(episode_seed(config.seed, episode.episode_id))
    start = time.perf_counter()
    headings: list[float] = []
    kv_bytes, lat = [], {"gfm": [], "retention": [], "vlm": [], "env": []}
    held, call_steps, true_rooms, p_stop, stop_won, subgoal_probs = [], [], [], [], [], []
    taken, forced = 0, False
    from adageovln.envs.world.subgoals import NextRoomOracle, left_room, room_types, route_rooms_walked, route_waypoints
    from adageovln.policy.agent import stop_probability

    # the built-in world knows the room the agent stands in and the one its route enters next: a
    # room-hint policy is scored on the one its hints name (`room_source`)
    score_rooms = agent.processor.room_hints and hasattr(env, "house")
    next_rooms: NextRoomOracle | None = None

    def call(obs) -> list[int]:
        room = None
        if score_rooms:
            true_rooms.append(next_rooms.room() if next_rooms is not None
                              else int(room_types(env.house, env.position[None])[0]))
            room = true_rooms[-1] if config.room_oracle else None
        actions = agent.act(obs.rgb, room=room)
        stats = agent.last_stats
        kv_bytes.append(stats.kv_bytes)
        lat["gfm"].append(stats.latency_gfm_s)
        lat["retention"].append(stats.latency_retention_s)
        lat["vlm"].append(stats.latency_vlm_s)
        call_steps.append(taken)
        first = agent.decisions[-1].first_logits  # every eval call decides (nothing is executed for it)
        p_stop.append(round(stop_probability(agent.processor, first), 6))
        stop_won.append(bool(first[STOP] >= first.max()))
        if agent.decisions[-1].subgoal_probs is not None:
            subgoal_probs.append([round(float(p), 6) for p in agent.decisions[-1].subgoal_probs])
        probe.sample(stats.step)
        if views_dir is not None:
            held.append(frames_held(agent.memory, agent.step))
        return actions

    def actor(env_, episode_):
        nonlocal next_rooms
        if score_rooms and agent.processor.config.room_source == "next":  # the house is the episode's after the reset
            next_rooms = NextRoomOracle(env.house, route_waypoints(env, episode))
        agent.reset(episode.instruction_text, {"episode_id": episode.episode_id, "scene_id": episode.scene_id})
        probe.start_episode()
        chunks = agent_chunks(agent, call, f"the agent (episode {episode.episode_id})")

        def act(obs, info) -> int:
            nonlocal taken, forced
            action = chunks(obs, info)
            if config.force_stop_at is not None and taken >= config.force_stop_at and action != STOP:
                action, forced = STOP, True
            taken += 1
            return action

        return act

    def observe(obs, done: bool) -> None:
        headings.append(quaternion_to_heading(obs.rotation))
        if next_rooms is not None:
            next_rooms.see(env.position)
        if views_dir is not None and not done:
            _save_thumbnail(obs.rgb, views_dir / f"frame_{len(headings) - 1:04d}.jpg")

    if views_dir is not None:
        views_dir.mkdir(parents=True, exist_ok=True)
    done = rollout(env, episode, actor, observe=observe)
    info, steps = done.info, len(done.actions)
    lat["env"] = done.env_seconds
    probe.sample(agent.step, last=True)
    trajectory = info["trajectory"]
    record = {
        "episode_id": str(episode.episode_id),
        "scene_id": episode.scene_id,
        "instruction": episode.instruction_text,
        "rank": rank,
        "metrics": info["metrics"],
        "steps": steps,
        "stop": bool(trajectory["stop"]) and not forced,
        "forced_stop": forced,
        "positions": trajectory["positions"],
        "headings": [round(h, 6) for h in headings],
        "actions": trajectory["actions"],
        "distance_to_goal": trajectory["distance_to_goal"],
        "goal": list(episode.goal_position),
        "reference_path": [list(p) for p in episode.reference_path],
        "agent_call_steps": call_steps,
        "p_stop": p_stop,  # per call: P(STOP) over the actions' first tokens, and whether STOP tops them
        "stop_won": stop_won,
        # per call, for a policy with a sub-goal head: its softmax over the head's classes (subgoal_target)
        **({"subgoal_probs": subgoal_probs, "subgoal_target": agent.policy.config.subgoal_target}
           if subgoal_probs else {}),
        "blocked_calls": agent.blocked_calls,  # calls at which turn_when_blocked ruled MOVE_FORWARD out
        "route_budget_m": agent.route_budget_m,  # the odometry at which the route_distance rule STOPs (None: off)
        "goal_room_class": agent.goal_room_class,  # the goal's room type the goal_room rule waits for (None: off/none)
        # the landmark phrase and room class the goal_detector rule looks for (None: off/none), their Ps per call
        **({"goal_phrase": agent.goal_phrase, "goal_detector_room": agent.goal_detector_room,
            "goal_detector_p": agent.goal_detector_p, "goal_detector_room_p": agent.goal_detector_room_p}
           if agent.goal_detector is not None else {}),
        "kv_bytes": kv_bytes,
        "latency_s": lat,
        "memory": {"gfm_kv": _per_episode(kv_bytes), **probe.summary()},
        "wall_s": time.perf_counter() - start,
    }
    if hasattr(env, "house") and env.house.rooms:  # the built-in world: did agent and route leave the start room?
        start = env.house.room_at(float(trajectory["positions"][0][0]), float(trajectory["positions"][0][2]))
        record["left_start_room"] = left_room(env.house, start, trajectory["positions"])
        route = route_waypoints(env, episode)
        record["route_leaves_start_room"] = left_room(env.house, start, route)
        record.update(route_rooms_walked(env.house, [trajectory["positions"][0], *route], trajectory["positions"]))
    if true_rooms:  # the rooms the policy named against the true ones (told to it under room_oracle), per call
        record["room_accuracy"] = sum(a == b for a, b in zip(agent.rooms, true_rooms, strict=True)) / len(true_rooms)
        record["true_rooms"] = true_rooms
    if "instruction_from" in episode.info:  # a language control: another path's instruction
        record["instruction_from"] = episode.info["instruction_from"]
    if "habitat_metrics" in info:
        record["habitat_metrics"] = info["habitat_metrics"]
    if views_dir is not None:
        record["view"] = {"frames": f"views/{views_dir.name}", "held": held}
    return record


def _per_episode(values: list[int]) -> dict[str, float]:
    return {"mean": sum(values) / len(values), "peak": float(max(values)), "samples": len(values)}


def _save_thumbnail(rgb, path: Path) -> None:
    from PIL import Image

    image = Image.fromarray(rgb)
    h = max(1, round(image.height * THUMBNAIL_WIDTH / image.width))
    image.resize((THUMBNAIL_WIDTH, h)).save(path, quality=80)


# ---------------------------------------------------------------------------------------- run
def prepare_run_dir(config: EvalConfig, resume: bool, shard: Shard | None = None) -> Path:
    """Create the run folder, or check that the existing one holds the same evaluation; called
    only once the inputs are validated (`check_inputs`). Without `resume` any earlier results are
    refused; for one rank of a sharded run (`shard`) those are its own rank file and rank files of
    another world size (the other ranks of this run may have written theirs already). A folder
    that holds a config but no episode record (a start that failed before its first episode) is
    taken over: its config and plan are replaced."""
    out = Path(config.output_dir)
    existing = out / "config.json"
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a run folder; pass a folder path")
    if existing.is_file():
        try:
            old = EvalConfig.load(existing)
            same = old.config_hash() == config.config_hash()
        except (ConfigError, CheckpointError) as exc:  # an older or damaged config, or its checkpoint gone
            old, same = None, False
            reason = str(exc)
        if not same and any(run_records(out)):
            if old is None:
                raise RunFolderError(f"{out} holds results of a run whose config cannot be read ({reason}); "
                                     f"pass another --out")
            diff = sorted(k for k, v in config.measured_dict().items() if old.measured_dict().get(k) != v)
            raise RunFolderError(
                f"{out} holds results of a different evaluation (fields differ: {diff}); "
                f"pass another --out, or the same settings to resume it"
            )
        if same and not resume and any(_earlier_results(out, shard)):
            raise RunFolderError(f"{out} already holds results; pass --resume to continue it or --out for a new run")
        if not same:  # nothing was recorded under the old config (a failed start): clear what it wrote
            for stale in [existing, out / "plan.json", *out.glob("rank*of*.meta.json"), *out.glob("rank*of*.done"),
                          *out.glob("episodes.rank*of*.jsonl")]:
                stale.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    if not existing.is_file():
        config.with_checkpoint_digest().save(existing)
    return out


def _earlier_results(out: Path, shard: Shard | None) -> list[Path]:
    files = sorted(out.glob("episodes.rank*of*.jsonl"))
    if shard is None:
        return files
    own = rank_file(out, shard.rank, shard.world)
    return [f for f in files if f == own or not f.name.endswith(f"of{shard.world}.jsonl")]


def run_eval(config: EvalConfig, resume: bool = False, shard: Shard | None = None) -> dict[str, Any] | None:
    """Evaluate; returns the merged summary when this process merged it, else None (other ranks
    still running; `adageovln merge RUN` gathers what exists at any time)."""
    shard = shard or Shard.from_env()
    device = resolve_device(config.device)
    torch.set_num_threads(config.threads or (1 if device.type == "cpu" else torch.get_num_threads()))
    planned = check_inputs(config)
    policy = load_policy(config, device)
    from adageovln.policy import Agent

    agent = Agent(policy, config.retention, retention_kwargs(config), reuse_history=config.reuse_history,
                  decoding=config.decoding, stop_threshold=config.stop_threshold,
                  stop_after_forward=config.stop_after_forward, turn_when_blocked=config.turn_when_blocked,
                  route_distance=route_distance_model(config), route_distance_factor=config.route_distance_factor,
                  goal_room=goal_room_rule(config), goal_detector=goal_detector_rule(config))
    run_dir = prepare_run_dir(config, resume, shard)  # nothing is written before the inputs are valid
    env, _, env_facts = make_env(config)
    write_json(run_dir / "plan.json", {"episodes": [str(e.episode_id) for e in planned], "world_size": shard.world})
    mine = shard_episodes(planned, shard)
    done_ids = {str(r["episode_id"]) for r in run_records(run_dir)} if resume else set()
    todo = [e for e in mine if str(e.episode_id) not in done_ids]
    meta = {
        "versions": package_versions(config.backend),
        "device": device_description(device),
        "env": env_facts,
        "checkpoint": {"path": str(config.checkpoint_folder()), "sha256": checkpoint_digest(config.checkpoint_folder()),
                       "fusion": policy.config.fusion_config.mapping,
                       "vlm_preset": policy.config.vlm_preset, "gfm_preset": policy.config.gfm_preset,
                       # the window length the agent ran (after --window-turns); None: per-step prompt
                       "window_turns": (policy.processor.config.window_turns
                                        if policy.processor.config.prompt_mode == "dialogue" else None)},
        "budget_scaling": budget_scaling(agent, policy),
    }
    write_json(run_dir / f"rank{shard.rank}of{shard.world}.meta.json", meta)
    path = rank_file(run_dir, shard.rank, shard.world)
    repair_tail(path)
    probe = MemoryProbe(device, config.memory_sample_every)
    views_left = max(0, config.view_episodes - sum(1 for r in run_records(run_dir) if "view" in r and r["rank"] == shard.rank))
    progress = _progress(len(mine), len(mine) - len(todo), shard, config.progress)
    successes = [float(r["metrics"]["success"]) for r in run_records(run_dir) if str(r["episode_id"]) in
                 {str(e.episode_id) for e in mine}] if resume else []
    try:
        for episode in todo:
            views = run_dir / "views" / _safe(str(episode.episode_id)) if views_left > 0 else None
            record = run_episode(env, agent, episode, config, probe, views, shard.rank)
            record["preset"] = env_facts["camera_preset"]
            views_left -= views is not None
            append_record(path, record)
            successes.append(float(record["metrics"]["success"]))
            if progress is not None:
                progress.update(1)
                progress.set_postfix(SR=f"{100 * sum(successes) / len(successes):.1f}%",
                                     steps=record["steps"], refresh=True)
    finally:
        if progress is not None:
            progress.close()
        env.close()
    done_file(run_dir, shard.rank, shard.world).write_text(json.dumps({"episodes": len(mine)}) + "\n")
    if all(done_file(run_dir, r, shard.world).exists() for r in range(shard.world)):
        return merge_run(run_dir, meta)
    return None


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


def _progress(total: int, initial: int, shard: Shard, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    desc = "episodes" if shard.world == 1 else f"rank {shard.rank}/{shard.world}"
    return tqdm(total=total, initial=initial, desc=desc, unit="ep", position=shard.rank, dynamic_ncols=True)
