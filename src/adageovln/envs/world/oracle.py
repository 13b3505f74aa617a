"""Oracle followers that emit discrete VLN-CE actions.

`PathFollower` visits waypoints in order (an episode's reference path, or just its goal) along the
geodesic: at every step it compares, for each of the 360/turn headings, how much one MOVE_FORWARD
from that heading (with the env's collision and sliding) reduces the geodesic distance to the
current waypoint; it moves forward when the current heading is (within 2 cm) the best, and turns
towards the best heading otherwise. A waypoint counts as reached within `waypoint_radius` (0.5 m),
the last one within `goal_radius` (0.25 m, habitat-style), where the follower calls STOP.
`PathFollower(grid, [goal])` is the shortest-path-to-goal oracle from any state (DAgger labels).
`rollout` runs one episode in a `WorldEnv` and returns the gt record and, optionally, the
(observation, action) pairs; `oracle_frames` gives its observations of a built world's episodes.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from adageovln.constants import DEFAULT_CAMERA_PRESET, MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from adageovln.envs.world.navgrid import NavGrid


class PathFollower:
    """Greedy geodesic follower through `waypoints` (world points [x, y, z]) on `grid`."""

    def __init__(self, grid: NavGrid, waypoints, forward_step: float = 0.25, turn_angle_deg: float = 15.0,
                 goal_radius: float = 0.25, waypoint_radius: float = 0.5, allow_sliding: bool = True):
        pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            raise ValueError("PathFollower needs at least one waypoint")
        self.grid = grid
        self.points = pts
        self.forward_step = forward_step
        self.turn = math.radians(turn_angle_deg)
        self.n_headings = max(1, int(round(2 * math.pi / self.turn)))
        self.goal_radius = goal_radius
        self.waypoint_radius = waypoint_radius
        self.allow_sliding = allow_sliding
        self.index = 0
        self._fields: dict[int, np.ndarray] = {}
        self._offsets = np.arange(self.n_headings) * self.turn  # heading + offset k: k left turns

    def _field(self) -> np.ndarray:
        if self.index not in self._fields:
            self._fields[self.index] = self.grid.distance_field(self.points[self.index])
        return self._fields[self.index]

    def _gains(self, field: np.ndarray, p: np.ndarray, heading: float, here: float) -> np.ndarray | None:
        """How much one MOVE_FORWARD from each heading offset (`[n_headings]`, k left turns)
        reduces the distance `here` (finite) in `field`; -inf where the move stays put or leaves
        the field's reach. None when the current heading already gains a full step."""
        ahead, _ = self.grid.try_move(p, self.forward_step * np.array([-math.sin(heading), 0.0, -math.cos(heading)]),
                                      self.allow_sliding)
        if here - self.grid.lookup(field, ahead) >= self.forward_step - 0.02:
            return None
        h = heading + self._offsets
        moves = self.forward_step * np.stack([-np.sin(h), np.zeros_like(h), -np.cos(h)], axis=1)
        new, _ = self.grid.try_move_many(p, moves, self.allow_sliding)
        gains = here - self.grid.lookup_many(field, new)  # inf distance -> -inf gain
        gains[np.linalg.norm(new - p, axis=1) <= 1e-4] = -np.inf
        return gains

    def distance(self, position) -> float:
        """The geodesic distance (m) from `position` (world [3]) to the current waypoint (inf where
        the grid does not join them)."""
        return self.grid.lookup(self._field(), np.asarray(position, dtype=np.float64))

    def act(self, position, heading: float) -> int:
        """The next action id for an agent at `position` (world [3]) with `heading` (radians)."""
        p = np.asarray(position, dtype=np.float64)
        last = len(self.points) - 1
        while self.index < last and np.linalg.norm((self.points[self.index] - p)[[0, 2]]) <= self.waypoint_radius:
            self.index += 1
        if self.index == last and np.linalg.norm((self.points[last] - p)[[0, 2]]) <= self.goal_radius:
            return STOP
        field = self._field()
        here = self.grid.lookup(field, p)
        if math.isfinite(here):
            gains = self._gains(field, p, heading, here)
            if gains is None:
                return MOVE_FORWARD  # no heading can gain more than one step (the geodesic is 1-Lipschitz)
        else:  # the grid does not join the agent to this waypoint
            gains = np.full(self.n_headings, -np.inf)
        best = float(gains.max())
        if best <= 1e-6:
            if self.index < last:
                self.index += 1
                return self.act(p, heading)
            return STOP  # no move gets closer to the goal
        if gains[0] >= best - 0.02:
            return MOVE_FORWARD
        k = int(np.argmax(gains))
        return TURN_LEFT if k <= self.n_headings // 2 else TURN_RIGHT


def rollout(env, episode, waypoints=None, collect_observations: bool = False):
    """Run the oracle through one episode of `env` (a WorldEnv).

    waypoints: what to follow (default: the episode's reference path). Returns (gt, steps, info):
    gt = {"locations", "actions", "forward_steps"} in the gt-file layout (locations: the start and
    the position after every action); steps = [(observation, action), ...] when
    `collect_observations` (the observation each action was chosen from), else []; info = the env's
    final info (metrics and trajectory). The oracle's own STOP ends the episode; if it has not
    stopped by the env's step limit the episode times out (metrics then show the failure).
    """
    obs = env.reset(episode)
    agent = env.config.agent
    follower = PathFollower(env.grid, episode.reference_path if waypoints is None else waypoints,
                            agent.forward_step, agent.turn_angle_deg, allow_sliding=agent.allow_sliding)
    locations = [env.position.tolist()]
    actions: list[int] = []
    pairs = []
    done, info = False, {}
    while not done:
        action = follower.act(env.position, env.heading)
        if collect_observations:
            pairs.append((obs, action))
        obs, done, info = env.step(action)
        actions.append(action)
        locations.append(env.position.tolist())
    gt = {"locations": locations, "actions": actions, "forward_steps": sum(1 for a in actions if a == MOVE_FORWARD)}
    return gt, pairs, info


def oracle_frames(world_dir, dataset: str = "r2r", split: str = "train", episodes: int = 13, max_frames: int = 60,
                  camera_preset: str = DEFAULT_CAMERA_PRESET) -> Iterator[list[np.ndarray]]:
    """The oracle's RGB observations (uint8 `[H, W, 3]`, at most `max_frames` per episode) on each
    of the first `episodes` episodes of (dataset, split) of a built world (`adageovln world build
    --out DIR`), one list per episode (budget calibration's frames)."""
    from pathlib import Path

    from adageovln.data import load_episodes
    from adageovln.envs.world.env import WorldEnv, WorldEnvConfig

    world_dir = Path(world_dir)
    chosen = load_episodes(world_dir, dataset, split)[:episodes]
    if not chosen:
        raise ValueError(f"calibration world: no {dataset}/{split} episodes under {world_dir}")
    env = WorldEnv(WorldEnvConfig(camera_preset=camera_preset, render_depth=False, max_steps=max_frames),
                   scenes_dir=world_dir / "scenes")
    try:
        for episode in chosen:
            _, steps, _ = rollout(env, episode, collect_observations=True)
            yield [obs.rgb.copy() for obs, _ in steps[:max_frames]]
    finally:
        env.close()
