"""The agent's own odometry: where its actions have taken it, from the actions alone or from
positions a robot measures.

VLN-CE's actions are fixed: MOVE_FORWARD moves `FORWARD_STEP_M` (0.25 m) along the heading, a turn
rotates by `TURN_ANGLE_DEG` (15°). Dead reckoning integrates them from the episode's start, with
one fact from the camera: a MOVE_FORWARD after which the frame did not change (the agent bumped
into something; a simulator renders the same view) did not move it. A move that slid along a wall
is counted as a full step along the heading, the error dead reckoning has.

- `DeadReckoning()`: `.step(action, moved)`, `.path_m` (metres of forward moves that moved),
  `.displacement_m` (straight-line metres from the start), `.forward_moves` (every MOVE_FORWARD).
- `record_odometry(actions, positions)`: the odometry before each step of an evaluation record,
  a forward move counted as blocked where the recorded position did not change (what the frame
  comparison sees, since a blocked move leaves position and heading, so the view, unchanged).
- `MeasuredOdometry(start)`: the same quantities from measured positions (a robot's own odometry,
  the serving protocol's `pose.position`): `.step(action, position)` adds the straight distance
  between consecutive positions to the path and says whether a MOVE_FORWARD was blocked (it moved
  less than `BLOCKED_FRACTION` of a forward step). On a real camera no two frames are equal, so
  this is how a robot tells a blocked move. `measured_point(position)` checks one such position.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from adageovln.constants import FORWARD_STEP_M, MOVE_FORWARD, TURN_ANGLE_DEG, TURN_LEFT, TURN_RIGHT

BLOCKED_FRACTION = 0.2  # a measured MOVE_FORWARD shorter than this share of FORWARD_STEP_M was blocked


class DeadReckoning:
    """Position (x, z in the start's frame, metres) and heading (radians, counter-clockwise) of the
    agent integrated from its actions."""

    def __init__(self) -> None:
        self.x = self.z = self.heading = 0.0
        self.path_m = 0.0
        self.forward_moves = 0

    @property
    def displacement_m(self) -> float:
        """Straight-line metres from the start."""
        return math.hypot(self.x, self.z)

    def step(self, action: int, moved: bool = True) -> None:
        """Integrate one executed action; `moved` False: a MOVE_FORWARD that was blocked."""
        if action == MOVE_FORWARD:
            self.forward_moves += 1
            if moved:
                self.x -= FORWARD_STEP_M * math.sin(self.heading)
                self.z -= FORWARD_STEP_M * math.cos(self.heading)
                self.path_m += FORWARD_STEP_M
        elif action in (TURN_LEFT, TURN_RIGHT):
            self.heading += math.radians(TURN_ANGLE_DEG) * (1.0 if action == TURN_LEFT else -1.0)


def record_odometry(actions: list[int], positions: list) -> list[tuple[float, float]]:
    """(path m, displacement m) before each step 0..T of a record's `actions` (T) and
    `positions` (T + 1): a forward move whose next position equals its last was blocked."""
    if len(positions) != len(actions) + 1:
        raise ValueError(f"record_odometry: {len(positions)} positions for {len(actions)} actions (needs one more)")
    odometry = DeadReckoning()
    out = [(0.0, 0.0)]
    for action, before, after in zip(actions, positions[:-1], positions[1:], strict=True):
        odometry.step(action, moved=list(before) != list(after))
        out.append((odometry.path_m, odometry.displacement_m))
    return out


class MeasuredOdometry:
    """Path and straight-line distance (metres) of measured positions since the episode's start.
    Positions are [x, y, z] in metres in any fixed frame (3-D distances: the up axis need not be
    known)."""

    def __init__(self, start) -> None:
        self.start = self.last = measured_point(start)
        self.path_m = 0.0
        self.forward_moves = 0

    @property
    def displacement_m(self) -> float:
        """Straight-line metres from the start."""
        return float(np.linalg.norm(self.last - self.start))

    def step(self, action: int | None, position) -> bool:
        """Integrate one executed action (None: a frame no action of the agent's preceded) and the
        position measured after it; returns whether it was a MOVE_FORWARD that did not move (less
        than `BLOCKED_FRACTION` of a step)."""
        point = measured_point(position)
        moved = float(np.linalg.norm(point - self.last))
        self.path_m += moved
        self.last = point
        self.forward_moves += action == MOVE_FORWARD
        return action == MOVE_FORWARD and moved < BLOCKED_FRACTION * FORWARD_STEP_M


def measured_point(position) -> np.ndarray:
    """float64 [3] of a measured position: three finite real numbers [x, y, z] (metres), as a list,
    tuple or array; anything else is one ValueError."""
    values = list(position) if isinstance(position, (list, tuple, np.ndarray)) else []
    if len(values) != 3 or not all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))
                                   and math.isfinite(v) for v in values):
        raise ValueError(f"a measured position must be three finite numbers [x, y, z] (metres), got {position!r}")
    return np.array(values, dtype=np.float64)
