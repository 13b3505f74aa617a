"""How far an instruction's route goes, read from its words alone: a progress estimate for STOP.

A route of VLN-CE is described step by step ("walk out of the bedroom into the hall, ... enter
the kitchen, stand beside the plant"), so how far it goes is partly in the words: how many rooms
and turns are named, and which. `RouteDistanceModel` is a ridge regression from an instruction's
word counts to the log of one of two distances of its episode, fitted in closed form on a training
split:

- `path_length`: metres along the reference path (the sum of the straight segments between its
  waypoints);
- `displacement`: the straight line from the start to the goal.

It reads no frame and knows nothing of the house beyond what the training instructions taught it.

The Agent's `route_distance` rule (`Agent(route_distance=model, route_distance_factor=f)`, `eval
--stop-at-route-distance MODEL.json`) answers STOP by itself once its own odometry
(`policy.odometry.DeadReckoning`: the metres its forward moves covered, or how far those moves have
taken it from the start, as the model's target says) reaches f × the model's prediction: a
decision rule beside the argmax, for a policy that walks the route but cannot tell when it has
arrived. A walk that detours adds path but not displacement. It is not the default and is always
named where a result uses it.

- `words(text)`: the tokens the model counts (lower-case words, "." and ",").
- `route_length_m(reference_path)`, `start_goal_m(episode)`: the two targets of an episode.
- `RouteDistanceModel.fit(instructions, distances_m, target, ridge)`, `.predict(instruction)`
  (metres), `.save(path)` / `RouteDistanceModel.load(path)` (JSON, with the fit's report).
- `target_m(episode, target)`: that distance of an `Episode`.

Fitting from a dataset's files and scoring on held-out episodes is `training.route_distance_fit`.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adageovln.errors import DatasetError

_WORD = re.compile(r"[a-z]+|[.,]")
DEFAULT_RIDGE = 30.0  # chosen by fitting world_v2's train paths and scoring world_v4's, and the reverse
TARGETS = ("path_length", "displacement")  # what a model predicts; which odometry the Agent compares it with
FIT_HINT = "write one with `adageovln fit-route-distance --episodes ROOT --out FILE.json`"


def words(text: str) -> list[str]:
    """The tokens a `RouteDistanceModel` counts: lower-case runs of letters, and "." and ","."""
    return _WORD.findall(text.lower())


def route_length_m(reference_path) -> float:
    """Metres along `reference_path` ([[x, y, z], ...]): the sum of its straight segments."""
    points = [tuple(float(v) for v in p) for p in reference_path]
    return float(sum(math.dist(a, b) for a, b in itertools.pairwise(points)))


def start_goal_m(episode) -> float:
    """Straight-line metres from an `Episode`'s start to its goal."""
    return float(math.dist(episode.start_position, episode.goal_position))


def target_m(episode, target: str) -> float:
    """The `target` distance (metres) of an `Episode`: its reference path's length or its start-goal line."""
    return route_length_m(episode.reference_path) if target == "path_length" else start_goal_m(episode)


def check_target(target: str) -> None:
    if target not in TARGETS:
        raise ValueError(f"a route-distance target must be one of {TARGETS}, got {target!r}")


@dataclass
class RouteDistanceModel:
    """log(`target` distance in m) = `bias` + Σ_w count(w) · `weights[w]` over the instruction's
    `words`; words never seen in fitting count nothing. `report` keeps how it was fitted."""

    weights: dict[str, float]
    bias: float
    target: str = "path_length"
    report: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_target(self.target)

    @classmethod
    def fit(cls, instructions: list[str], distances_m: list[float], target: str = "path_length",
            ridge: float = DEFAULT_RIDGE) -> RouteDistanceModel:
        """Closed-form ridge regression (penalty `ridge` on the word weights, not on the bias) of
        log(`distances_m`) on the word counts of `instructions`."""
        check_target(target)
        if len(instructions) != len(distances_m) or len(instructions) < 2:
            raise ValueError(f"RouteDistanceModel.fit needs as many distances as instructions, at least 2; got "
                             f"{len(instructions)} instructions and {len(distances_m)} distances")
        if ridge <= 0:
            raise ValueError(f"RouteDistanceModel.fit: ridge must be > 0, got {ridge}")
        bad = [x for x in distances_m if not (x > 0 and math.isfinite(x))]
        if bad:
            raise ValueError(f"RouteDistanceModel.fit: every distance must be a positive number of metres, got {bad[0]}")
        vocab: dict[str, int] = {}
        for text in instructions:
            for w in words(text):
                vocab.setdefault(w, len(vocab))
        counts = np.zeros((len(instructions), len(vocab)))
        for row, text in enumerate(instructions):
            for w in words(text):
                counts[row, vocab[w]] += 1
        log_distance = np.log(np.asarray(distances_m, dtype=np.float64))
        mean_x, mean_y = counts.mean(0), log_distance.mean()
        x = counts - mean_x
        w = np.linalg.solve(x.T @ x + ridge * np.eye(len(vocab)), x.T @ (log_distance - mean_y))
        report = {"episodes": len(instructions), "words": len(vocab), "ridge": ridge,
                  "geometric_mean_m": float(math.exp(mean_y))}
        return cls({word: float(w[i]) for word, i in vocab.items()}, float(mean_y - mean_x @ w), target, report)

    def predict(self, instruction: str) -> float:
        """The distance (metres) of the model's `target` that the words of `instruction` suggest."""
        return math.exp(self.bias + sum(self.weights.get(w, 0.0) for w in words(instruction)))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"kind": "route_distance", "target": self.target, "bias": self.bias,
                                          "weights": self.weights, "report": self.report}, indent=1))

    @classmethod
    def load(cls, path: str | Path) -> RouteDistanceModel:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(f"{path}: not a readable route-distance model ({e}); {FIT_HINT}") from None
        if not isinstance(data, dict) or data.get("kind") != "route_distance" or data.get("target") not in TARGETS:
            raise DatasetError(f"{path} is not a route-distance model (\"kind\": \"route_distance\" and a target in "
                               f"{TARGETS}); {FIT_HINT}")
        return cls({str(k): float(v) for k, v in data["weights"].items()}, float(data["bias"]), data["target"],
                   data.get("report", {}))
