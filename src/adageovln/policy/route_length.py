"""How far an instruction's route goes, read from its words alone: a progress estimate for STOP.

A route of VLN-CE is described step by step ("walk out of the bedroom into the hall, ... enter
the kitchen, stand beside the plant"), so its length is partly in the words: how many rooms and
turns are named, and which. `RouteLengthModel` is a ridge regression from an instruction's word
counts to the log of its reference path's length in metres (the sum of the straight segments
between the path's waypoints), fitted in closed form on a training split's episodes. It reads no
frame and knows nothing of the house beyond what the training instructions taught it.

The Agent's `route_length` rule (`Agent(route_length=model, route_length_factor=f)`, `eval
--stop-at-route-length MODEL.json`) answers STOP by itself once its own odometry (MOVE_FORWARD
actions taken × `FORWARD_STEP_M`) reaches f × the predicted length: a decision rule beside the
argmax, for a policy that walks the route but cannot tell when it has arrived. It is not the
default and is always named where a result uses it.

- `words(text)`: the tokens the model counts (lower-case words, "." and ",").
- `route_length_m(reference_path)`: metres along a path's waypoints.
- `RouteLengthModel.fit(instructions, lengths_m, ridge)`, `.predict(instruction)` (metres),
  `.save(path)` / `RouteLengthModel.load(path)` (JSON, with the fit's report).
- `fit_from_episodes(sources, dataset, split, ridge)`: the model of every episode of one split of
  one or more dataset roots; `held_out_report(model, episodes)`: Pearson r of the predicted and the
  true lengths and the mean |log(predicted / true)| on other episodes.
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


def words(text: str) -> list[str]:
    """The tokens a `RouteLengthModel` counts: lower-case runs of letters, and "." and ","."""
    return _WORD.findall(text.lower())


def route_length_m(reference_path) -> float:
    """Metres along `reference_path` ([[x, y, z], ...]): the sum of its straight segments."""
    points = [tuple(float(v) for v in p) for p in reference_path]
    return float(sum(math.dist(a, b) for a, b in itertools.pairwise(points)))


@dataclass
class RouteLengthModel:
    """log(length in m) = `bias` + Σ_w count(w) · `weights[w]` over the instruction's `words`;
    words never seen in fitting count nothing. `report` keeps how it was fitted."""

    weights: dict[str, float]
    bias: float
    report: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def fit(cls, instructions: list[str], lengths_m: list[float], ridge: float = DEFAULT_RIDGE) -> RouteLengthModel:
        """Closed-form ridge regression (penalty `ridge` on the word weights, not on the bias) of
        log(`lengths_m`) on the word counts of `instructions`."""
        if len(instructions) != len(lengths_m) or len(instructions) < 2:
            raise ValueError(f"RouteLengthModel.fit needs as many lengths as instructions, at least 2; got "
                             f"{len(instructions)} instructions and {len(lengths_m)} lengths")
        if ridge <= 0:
            raise ValueError(f"RouteLengthModel.fit: ridge must be > 0, got {ridge}")
        bad = [x for x in lengths_m if not (x > 0 and math.isfinite(x))]
        if bad:
            raise ValueError(f"RouteLengthModel.fit: every route length must be a positive number of metres, got {bad[0]}")
        vocab: dict[str, int] = {}
        for text in instructions:
            for w in words(text):
                vocab.setdefault(w, len(vocab))
        counts = np.zeros((len(instructions), len(vocab)))
        for row, text in enumerate(instructions):
            for w in words(text):
                counts[row, vocab[w]] += 1
        target = np.log(np.asarray(lengths_m, dtype=np.float64))
        mean_x, mean_y = counts.mean(0), target.mean()
        x = counts - mean_x
        w = np.linalg.solve(x.T @ x + ridge * np.eye(len(vocab)), x.T @ (target - mean_y))
        bias = float(mean_y - mean_x @ w)
        report = {"episodes": len(instructions), "words": len(vocab), "ridge": ridge,
                  "geometric_mean_length_m": float(math.exp(mean_y))}
        return cls({word: float(w[i]) for word, i in vocab.items()}, bias, report)

    def predict(self, instruction: str) -> float:
        """The route length (metres) the words of `instruction` suggest."""
        return math.exp(self.bias + sum(self.weights.get(w, 0.0) for w in words(instruction)))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps({"kind": "route_length", "bias": self.bias, "weights": self.weights,
                                          "report": self.report}, indent=1))

    @classmethod
    def load(cls, path: str | Path) -> RouteLengthModel:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(f"{path}: not a readable route-length model ({e}); write one with "
                               "`adageovln fit-route-length --episodes ROOT --out FILE.json`") from None
        if not isinstance(data, dict) or data.get("kind") != "route_length":
            raise DatasetError(f"{path} is not a route-length model (no \"kind\": \"route_length\"); write one with "
                               "`adageovln fit-route-length --episodes ROOT --out FILE.json`")
        return cls({str(k): float(v) for k, v in data["weights"].items()}, float(data["bias"]), data.get("report", {}))


def _episodes(sources, dataset: str, split: str) -> list:
    from adageovln.data.episodes import load_episodes

    episodes = [e for source in sources for e in load_episodes(source, dataset, split)]
    if len(episodes) < 2:
        raise DatasetError(f"{dataset} {split} of {[str(s) for s in sources]} holds {len(episodes)} episodes; "
                           "a route-length model needs at least 2")
    return episodes


def fit_from_episodes(sources, dataset: str = "r2r", split: str = "train",
                      ridge: float = DEFAULT_RIDGE) -> RouteLengthModel:
    """The model of every episode of (`dataset`, `split`) under each root in `sources`."""
    episodes = _episodes(sources, dataset, split)
    model = RouteLengthModel.fit([e.instruction_text for e in episodes],
                                 [route_length_m(e.reference_path) for e in episodes], ridge)
    model.report.update({"sources": [str(s) for s in sources], "dataset": dataset, "split": split})
    return model


def held_out_report(model: RouteLengthModel, sources, dataset: str, split: str) -> dict[str, Any]:
    """How `model` predicts the episodes of (`dataset`, `split`) under `sources`: Pearson r of the
    predicted and true lengths, the mean |log(predicted / true)|, and the same for a constant
    prediction of the fitting episodes' geometric mean length (the trivial baseline)."""
    episodes = _episodes(sources, dataset, split)
    true = np.array([route_length_m(e.reference_path) for e in episodes])
    if np.any(true <= 0):
        raise DatasetError(f"{dataset} {split} of {[str(s) for s in sources]} has an episode whose reference path "
                           "has no length")
    predicted = np.array([model.predict(e.instruction_text) for e in episodes])
    constant = model.report.get("geometric_mean_length_m")
    if constant is None:
        raise DatasetError("this route-length model has no geometric_mean_length_m in its report (the trivial baseline); "
                           "refit it with `adageovln fit-route-length`")
    return {"sources": [str(s) for s in sources], "dataset": dataset, "split": split, "episodes": len(episodes),
            "pearson_r": float(np.corrcoef(predicted, true)[0, 1]),
            "mean_abs_log_ratio": float(np.mean(np.abs(np.log(predicted / true)))),
            "constant_mean_abs_log_ratio": float(np.mean(np.abs(np.log(constant / true))))}
