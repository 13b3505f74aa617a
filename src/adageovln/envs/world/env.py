"""`WorldEnv`: the built-in world behind the `NavEnv` protocol.

Dynamics follow Habitat's VLN-CE task: MOVE_FORWARD moves `forward_step` metres along the heading
(colliding with walls and furniture, sliding along them when `allow_sliding`), TURN_LEFT / RIGHT
rotate by `turn_angle_deg` about +Y, STOP ends the episode, and an episode also ends after
`max_steps` actions (a failure). Distance to goal is geodesic on the house's NavGrid, recomputed
when the agent moved more than 1e-4 m (as habitat's DistanceToGoal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adageovln.constants import (
    DEFAULT_CAMERA_PRESET,
    FORWARD_STEP_M,
    MAX_STEPS,
    MOVE_FORWARD,
    STOP,
    SUCCESS_DISTANCE,
    TURN_ANGLE_DEG,
    TURN_LEFT,
    TURN_RIGHT,
)
from adageovln.envs.base import (
    CameraConfig,
    Observation,
    camera_preset,
    camera_to_world,
    forward_vector,
    heading_to_quaternion,
    quaternion_to_heading,
    wrap_angle,
)
from adageovln.envs.measures import EpisodeMeasures, MetricsConfig
from adageovln.envs.world.generator import CONNECTIVITY_RESOLUTION
from adageovln.errors import DatasetError


@dataclass
class AgentConfig:
    """Habitat's default agent: radius 0.1 m, height 1.5 m; VLN-CE's 0.25 m / 15 deg actions."""

    radius: float = 0.1
    height: float = 1.5
    forward_step: float = FORWARD_STEP_M
    turn_angle_deg: float = TURN_ANGLE_DEG
    allow_sliding: bool = True


@dataclass
class WorldEnvConfig:
    """camera_preset names a preset (`vlnce_224`, `streamvln_640x480`); `camera` overrides it."""

    camera_preset: str = DEFAULT_CAMERA_PRESET
    camera: CameraConfig | None = None
    agent: AgentConfig = field(default_factory=AgentConfig)
    max_steps: int = MAX_STEPS
    success_distance: float = SUCCESS_DISTANCE
    render_rgb: bool = True
    render_depth: bool = True
    exact_dtw: bool = False
    grid_resolution: float = CONNECTIVITY_RESOLUTION  # 0.05 m, the generator's connectivity check

    def resolved_camera(self) -> CameraConfig:
        return self.camera if self.camera is not None else camera_preset(self.camera_preset)


class WorldEnv:
    """A VLN-CE environment over built-in houses; drive it episode by episode.

    scenes_dir: folder of saved houses (from `adageovln world build`), optional; gt: episode id ->
    `GroundTruth` (enables nDTW/SDTW in the final metrics), optional.
    """

    def __init__(self, config: WorldEnvConfig | None = None, scenes_dir=None, gt: dict | None = None, store=None):
        from adageovln.envs.world.scenes import SceneStore

        self.config = config or WorldEnvConfig()
        self.camera = self.config.resolved_camera()
        self.store = store or SceneStore(scenes_dir, resolution=self.config.grid_resolution)
        self.gt = gt or {}
        self._renderer = None
        self.episode = None
        self.house = None
        self.grid = None
        self.done = True

    # ------------------------------------------------------------------ state
    @property
    def renderer(self):
        if self._renderer is None:
            from adageovln.envs.world.renderer import Renderer

            self._renderer = Renderer()
        return self._renderer

    @property
    def position(self) -> np.ndarray:
        return self._position.copy()

    @property
    def heading(self) -> float:
        return self._heading

    def distance_to_goal(self, position=None) -> float:
        return self.grid.lookup(self._goal_field, self._position if position is None else position)

    # ------------------------------------------------------------------ protocol
    def check_episode(self, episode) -> None:
        """A DatasetError naming the episode unless its scene loads, its start and goal are
        navigable for the agent and the goal is reachable from the start on this env's grid (a
        finite geodesic): a check of a whole split before a run starts, one distance field per
        goal (cached by the grid)."""
        try:
            grid = self.store.grid(episode.scene_id, self.config.agent.radius)
        except (ValueError, OSError) as exc:
            raise DatasetError(f"episode {episode.episode_id}: scene {episode.scene_id!r} cannot be loaded ({exc}); "
                               "is the episode file from this world build?") from None
        for name, point in (("start_position", episode.start_position), ("goal position", episode.goal_position)):
            if not grid.is_navigable(np.asarray(point, dtype=np.float64)):
                raise DatasetError(
                    f"episode {episode.episode_id}: {name} {list(point)} is not navigable in {episode.scene_id} for "
                    f"agent radius {self.config.agent.radius}; fix or drop that episode"
                )
        if not math.isfinite(grid.geodesic_distance(episode.start_position, episode.goal_position)):
            raise DatasetError(
                f"episode {episode.episode_id}: its goal {list(episode.goal_position)} is unreachable from its "
                f"start_position {list(episode.start_position)} in {episode.scene_id} on the env's "
                f"{grid.resolution} m grid (agent radius {self.config.agent.radius}); drop that episode from the "
                "split, or leave its path out with --paths"
            )

    def reset(self, episode) -> Observation:
        self.episode = episode
        self.house = self.store.house(episode.scene_id)
        self.grid = self.store.grid(episode.scene_id, self.config.agent.radius)
        start = np.asarray(episode.start_position, dtype=np.float64)
        if not self.grid.is_navigable(start):
            raise DatasetError(
                f"episode {episode.episode_id}: start_position {list(start)} is not navigable in {episode.scene_id} "
                f"for agent radius {self.config.agent.radius}"
            )
        self._position = start
        self._heading = quaternion_to_heading(episode.start_rotation)
        self._goal_field = self.grid.distance_field(episode.goal_position)
        self._distance = self.distance_to_goal()
        gt = self.gt.get(str(episode.episode_id))
        self.measures = EpisodeMeasures(
            start, self._distance, gt.locations if gt is not None else None,
            MetricsConfig(self.config.success_distance, self.config.exact_dtw),
        )
        self.collisions = 0
        self.steps = 0
        self.done = False
        if self.config.render_rgb or self.config.render_depth:
            self.renderer.set_house(self.house)
        return self._observe()

    def step(self, action: int) -> tuple[Observation, bool, dict[str, Any]]:
        if self.done:
            raise RuntimeError("WorldEnv.step called on a finished episode; call reset(episode) first")
        action = int(action)
        agent = self.config.agent
        collided = False
        if action == MOVE_FORWARD:
            new, collided = self.grid.try_move(self._position, agent.forward_step * forward_vector(self._heading),
                                               agent.allow_sliding)
            if np.linalg.norm(new - self._position) > 1e-4:
                self._position = new
                self._distance = self.distance_to_goal()
            self.collisions += int(collided)
        elif action in (TURN_LEFT, TURN_RIGHT):
            sign = 1.0 if action == TURN_LEFT else -1.0
            h = self._heading + sign * math.radians(agent.turn_angle_deg)
            self._heading = wrap_angle(h)
        elif action != STOP:
            raise ValueError(f"unknown action id {action}; expected STOP=0, MOVE_FORWARD=1, TURN_LEFT=2, TURN_RIGHT=3")
        self.steps += 1
        self.measures.update(action, self._position, self._distance)
        self.done = action == STOP or self.steps >= self.config.max_steps
        info: dict[str, Any] = {**self.measures.live(), "collisions": {"count": self.collisions, "is_collision": collided},
                                "position": self._position.tolist(), "heading": self._heading}
        if self.done:
            info["metrics"] = self.measures.final()
            info["trajectory"] = self.measures.record(self.episode.episode_id, scene_id=self.episode.scene_id)
        return self._observe(), self.done, info

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ rendering
    def _observe(self) -> Observation:
        c2w = camera_to_world(self._position, self._heading, self.camera.height)
        rgb, depth = None, None
        if self.config.render_rgb or self.config.render_depth:
            rgb, depth = self.renderer.render(c2w, self.camera, with_depth=self.config.render_depth)
        return Observation(
            rgb=rgb,
            depth=depth,
            intrinsics=self.camera.intrinsics(),
            position=self._position.copy(),
            rotation=heading_to_quaternion(self._heading),
            camera_to_world=c2w,
            instruction=self.episode.instruction_text,
            step=self.steps,
        )
