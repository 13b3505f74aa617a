"""The Habitat backend (optional extra): the `NavEnv` protocol over habitat-lab 0.2.4's VLN task.

Install and troubleshooting: docs/habitat.md. Nothing here imports habitat at module import; only
`HabitatEnv` does, when it is built. What is pure (and unit-tested without habitat):

- presets (`HABITAT_PRESETS`): camera, embodiment and task settings, written into every result;
  `streamvln` (StreamVLN / JanusVLN config/vln_r2r.yaml: 640x480 RGB, HFOV 79, default agent) is the
  default so numbers compare with theirs; `vlnce_224` (VLN-CE R2R task: 224x224, HFOV 90);
  `rxr_challenge` (VLN-CE RxR challenge embodiment: 640x480, HFOV 79, camera 0.88 m, radius 0.18,
  height 0.88, 30 deg turns, no sliding); `navila_512` (NaVILA: 512x512, HFOV 90, sliding).
- `habitat_overrides`: a preset and the dataset files as habitat-lab hydra overrides of
  `benchmark/nav/vln_r2r.yaml`.
- `habitat_dataset`: our `Episode`s (R2R-CE or RxR-CE) as an R2RVLN-v1 file. RxR-CE files lack the
  `instruction_vocab` that R2RVLN-v1 requires, and carry instruction fields its InstructionData
  does not take; the conversion writes an empty vocabulary and keeps only instruction_text (and
  instruction_tokens where present), so RxR-CE loads through the same task.
- `MeasureBridge`: per step, habitat's agent position and DistanceToGoal go into
  `adageovln.envs.measures.EpisodeMeasures`, so SR / SPL / OS / NE / nDTW / SDTW / TL follow
  the VLN-CE definitions (nDTW needs the gt file) whatever habitat-lab version computes its own;
  habitat's own measures are kept beside them (`info["habitat_metrics"]`), non-finite values as
  they are (counted by the summary, never averaged).
"""

from __future__ import annotations

import gzip
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from adageovln.config import preset_lookup
from adageovln.constants import MAX_STEPS, SUCCESS_DISTANCE
from adageovln.envs.base import CameraConfig, Observation, camera_to_world, heading_to_quaternion, quaternion_to_heading
from adageovln.errors import ConfigError, DependencyError

HABITAT_CONFIG = "benchmark/nav/vln_r2r.yaml"
ACTION_KEYS = {0: "stop", 1: "move_forward", 2: "turn_left", 3: "turn_right"}


@dataclass(frozen=True)
class HabitatPreset:
    """Camera, embodiment and task of one evaluation protocol (metres, degrees)."""

    name: str
    width: int
    height: int
    hfov: float
    sensor_height: float = 1.25
    agent_radius: float = 0.1
    agent_height: float = 1.5
    forward_step: float = 0.25
    turn_angle: float = 15.0
    allow_sliding: bool = True
    max_steps: int = MAX_STEPS
    success_distance: float = SUCCESS_DISTANCE
    source: str = ""

    def camera(self) -> CameraConfig:
        return CameraConfig(width=self.width, height_px=self.height, hfov_deg=self.hfov, height=self.sensor_height)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


HABITAT_PRESETS: dict[str, HabitatPreset] = {
    "streamvln": HabitatPreset("streamvln", 640, 480, 79.0,
                               source="StreamVLN / JanusVLN config/vln_r2r.yaml, habitat-lab 0.2.4 (default agent)"),
    "vlnce_224": HabitatPreset("vlnce_224", 224, 224, 90.0, source="VLN-CE habitat_extensions/config/vlnce_task.yaml"),
    "rxr_challenge": HabitatPreset("rxr_challenge", 640, 480, 79.0, sensor_height=0.88, agent_radius=0.18,
                                   agent_height=0.88, turn_angle=30.0, allow_sliding=False,
                                   source="VLN-CE rxr_vlnce_english_task.yaml (RxR-Habitat challenge embodiment)"),
    "navila_512": HabitatPreset("navila_512", 512, 512, 90.0, source="NaVILA evaluation/habitat_extensions/config/vlnce_task.yaml"),
}
DEFAULT_PRESET = "streamvln"


def habitat_preset(name: str) -> HabitatPreset:
    return preset_lookup(HABITAT_PRESETS, name, "habitat preset")


def habitat_overrides(preset: HabitatPreset, data_path: str | Path, scenes_dir: str | Path, split: str,
                      max_steps: int | None = None) -> list[str]:
    """Hydra overrides of habitat-lab 0.2.4's `benchmark/nav/vln_r2r.yaml` for a preset and a
    dataset file (`data_path` may hold `{split}`)."""
    agent = "habitat.simulator.agents.main_agent"
    rgb = f"{agent}.sim_sensors.rgb_sensor"
    steps = preset.max_steps if max_steps is None else max_steps
    return [
        f"habitat.environment.max_episode_steps={steps}",
        "habitat.environment.iterator_options.shuffle=False",
        "habitat.environment.iterator_options.max_scene_repeat_steps=-1",
        f"{rgb}.width={preset.width}",
        f"{rgb}.height={preset.height}",
        f"{rgb}.hfov={preset.hfov:g}",
        f"{rgb}.position=[0.0,{preset.sensor_height:g},0.0]",
        f"{agent}.radius={preset.agent_radius:g}",
        f"{agent}.height={preset.agent_height:g}",
        f"habitat.simulator.forward_step_size={preset.forward_step:g}",
        f"habitat.simulator.turn_angle={preset.turn_angle:g}",
        f"habitat.simulator.habitat_sim_v0.allow_sliding={preset.allow_sliding}",
        f"habitat.task.measurements.success.success_distance={preset.success_distance:g}",
        "habitat.dataset.type=R2RVLN-v1",
        f"habitat.dataset.split={split}",
        f"habitat.dataset.data_path={data_path}",
        f"habitat.dataset.scenes_dir={scenes_dir}",
    ]


def habitat_dataset(episodes: list) -> dict[str, Any]:
    """An R2RVLN-v1 file body for `adageovln.data.Episode`s of either dataset (see module doc)."""
    out = []
    for ep in episodes:
        instruction = {"instruction_text": ep.instruction_text}
        tokens = ep.instruction.get("instruction_tokens")
        if tokens is not None:
            instruction["instruction_tokens"] = list(tokens)
        out.append({
            "episode_id": str(ep.episode_id),
            "trajectory_id": str(ep.trajectory_id),
            "scene_id": ep.scene_id,
            "start_position": list(ep.start_position),
            "start_rotation": list(ep.start_rotation),
            "goals": [{"position": list(ep.goal_position), "radius": ep.goal_radius}],
            "reference_path": [list(p) for p in ep.reference_path],
            "instruction": instruction,
            "info": {k: v for k, v in ep.info.items() if k == "geodesic_distance"},
        })
    return {"episodes": out, "instruction_vocab": {"word_list": []}}


def write_habitat_dataset(path: str | Path, episodes: list) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump(habitat_dataset(episodes), f)
    return path


def quaternion_xyzw(q: Any) -> np.ndarray:
    """A rotation as float64 [4] = [x, y, z, w] from habitat-sim's `np.quaternion` (attributes
    w, x, y, z), a magnum-style object (`.vector`, `.scalar`) or a sequence already [x, y, z, w]."""
    if all(hasattr(q, k) for k in ("w", "x", "y", "z")):
        return np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if hasattr(q, "vector") and hasattr(q, "scalar"):
        v = q.vector
        return np.array([v[0], v[1], v[2], q.scalar], dtype=np.float64)
    arr = np.asarray(q, dtype=np.float64).reshape(-1)
    if arr.shape != (4,):
        raise ValueError(f"expected a quaternion [x, y, z, w], got {q!r}")
    return arr


class MeasureBridge:
    """Our VLN-CE measures fed by habitat's per-step state (see module doc)."""

    HABITAT_KEYS = ("distance_to_goal", "success", "spl", "oracle_success", "path_length", "ndtw", "sdtw")

    def __init__(self, episode, start_position, start_distance: float, gt=None, success_distance: float = SUCCESS_DISTANCE):
        from adageovln.envs.measures import EpisodeMeasures, MetricsConfig

        self.episode_id = str(episode.episode_id)
        self.scene_id = episode.scene_id
        self.measures = EpisodeMeasures(start_position, _finite_or_inf(start_distance),
                                        gt.locations if gt is not None else None, MetricsConfig(success_distance))

    def step(self, action: int, position, habitat_metrics: dict[str, Any], done: bool) -> dict[str, Any]:
        """info of one step: live measures; once `done` also metrics, trajectory and habitat's own."""
        distance = _finite_or_inf(habitat_metrics.get("distance_to_goal"))
        self.measures.update(action, np.asarray(position, dtype=np.float64), distance)
        info: dict[str, Any] = {**self.measures.live(), "position": [float(v) for v in position]}
        if done:
            info["metrics"] = self.measures.final()
            info["trajectory"] = self.measures.record(self.episode_id, scene_id=self.scene_id)
            info["habitat_metrics"] = {k: _plain(habitat_metrics[k]) for k in self.HABITAT_KEYS if k in habitat_metrics}
        return info


def _finite_or_inf(value: Any) -> float:
    """habitat reports an unreachable goal as inf or nan; both mean 'no path' here."""
    if value is None:
        return math.inf
    value = float(value)
    return value if math.isfinite(value) else math.inf


def _plain(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


class HabitatEnv:
    """NavEnv over habitat-lab's VLN task (habitat-sim/lab 0.2.4, Python 3.9; see docs/habitat.md).

    episodes: our `Episode`s (converted to an R2RVLN-v1 file under `work_dir`); scenes_dir: the
    folder holding mp3d/{scene}/{scene}.glb; gt: episode id -> GroundTruth (enables nDTW/SDTW).
    """

    def __init__(self, episodes: list, scenes_dir: str | Path, work_dir: str | Path, preset: str = DEFAULT_PRESET,
                 split: str = "val_unseen", gt: dict | None = None, max_steps: int | None = None) -> None:
        habitat = require_habitat()
        self.preset = habitat_preset(preset)
        self.camera = self.preset.camera()
        data_path = write_habitat_dataset(Path(work_dir) / split / f"{split}.json.gz", episodes)
        config = habitat.get_config(HABITAT_CONFIG, overrides=habitat_overrides(
            self.preset, Path(work_dir) / "{split}" / "{split}.json.gz", scenes_dir, split, max_steps))
        self._env = habitat.Env(config=config)
        self._by_id = {str(e.episode_id): i for i, e in enumerate(self._env.episodes)}
        self.gt = gt or {}
        self.data_path = data_path

    def reset(self, episode) -> Observation:
        eid = str(episode.episode_id)
        if eid not in self._by_id:
            raise KeyError(f"episode {eid} is not in the habitat dataset built from the split")
        self._env.current_episode = self._env.episodes[self._by_id[eid]]
        obs = self._env.reset()
        self.episode = episode
        state = self._env.sim.get_agent_state()
        metrics = self._env.get_metrics()
        self.bridge = MeasureBridge(episode, state.position, metrics.get("distance_to_goal", math.inf),
                                    self.gt.get(eid), self.preset.success_distance)
        self.steps = 0
        return self._observation(obs, state)

    def step(self, action: int) -> tuple[Observation, bool, dict[str, Any]]:
        obs = self._env.step({"action": ACTION_KEYS[int(action)]})
        self.steps += 1
        state = self._env.sim.get_agent_state()
        done = bool(self._env.episode_over)
        info = self.bridge.step(int(action), state.position, self._env.get_metrics(), done)
        return self._observation(obs, state), done, info

    def close(self) -> None:
        self._env.close()

    def _observation(self, obs: dict, state) -> Observation:
        rotation = quaternion_xyzw(state.rotation)
        heading = quaternion_to_heading(rotation)
        position = np.asarray(state.position, dtype=np.float64)
        return Observation(
            rgb=np.ascontiguousarray(np.asarray(obs["rgb"])[..., :3]),
            depth=None,
            intrinsics=self.camera.intrinsics(),
            position=position,
            rotation=heading_to_quaternion(heading),
            camera_to_world=camera_to_world(position, heading, self.camera.height),
            instruction=self.episode.instruction_text,
            step=self.steps,
        )


def require_habitat():
    """The `habitat` module, or a DependencyError saying how to install it."""
    try:
        import habitat
    except ImportError:
        raise DependencyError(
            "the habitat backend needs habitat-sim and habitat-lab 0.2.4 (Python 3.9, conda), which are not installed; "
            "see docs/habitat.md: conda install habitat-sim=0.2.4 withbullet headless -c conda-forge -c aihabitat; "
            "pip install habitat-lab==0.2.4 (or use --backend world)"
        ) from None
    return habitat


def habitat_split(config) -> tuple[Path, list, dict | None]:
    """(episode file, episodes, gt or None) of an EvalConfig with backend 'habitat'.

    config.data_dir: the `data/datasets` root (StreamVLN layout r2r/{split}/, rxr/{split}/ or the
    VLN-CE layout).
    """
    from adageovln.data.episodes import find_episode_file, find_gt_file, load_episodes, load_gt

    if config.data_dir is None:
        raise ConfigError("the habitat backend needs --data-dir (the data/datasets root with r2r/ or rxr/ episode files)")
    episode_file = find_episode_file(Path(config.data_dir), config.dataset, config.split)
    episodes = load_episodes(episode_file, config.dataset, config.split)
    gt_file = find_gt_file(episode_file)
    return episode_file, episodes, load_gt(gt_file) if gt_file.is_file() else None


def make_habitat_env(config) -> tuple[HabitatEnv, list, dict[str, Any]]:
    """(env, episodes, facts) for an EvalConfig with backend 'habitat' (the runner's factory).

    Episodes as `habitat_split`; scenes: `$ADAGEOVLN_SCENES` or `data/scene_datasets` beside the
    data root.
    """
    import os

    episode_file, episodes, gt = habitat_split(config)
    root = Path(config.data_dir)
    scenes = Path(os.environ.get("ADAGEOVLN_SCENES") or root.parent / "scene_datasets")
    preset_name = config.camera_preset or DEFAULT_PRESET
    habitat_preset(preset_name)  # an unknown name fails before habitat starts
    work = Path(config.output_dir) / "habitat_dataset"
    env = HabitatEnv(episodes, scenes, work, preset_name, config.split, gt, config.max_steps)
    facts = {"backend": "habitat", "episode_file": str(episode_file), "scenes_dir": str(scenes),
             "preset": env.preset.to_dict(), "camera_preset": preset_name,
             "success_distance": env.preset.success_distance}
    return env, episodes, facts
