"""Fit a `policy.route_distance.RouteDistanceModel` on a dataset split's episodes, and score it on others.

- `fit_from_episodes(sources, dataset, split, target, ridge)`: the model of every episode of one
  split of one or more dataset roots (a world build folder, a VLN-CE data root).
- `held_out_report(model, sources, dataset, split)`: Pearson r of predicted and true distances and
  the mean |log(predicted / true)| on other episodes, beside a constant prediction's (the fitting
  episodes' geometric mean).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from adageovln.data.episodes import load_episodes
from adageovln.errors import DatasetError
from adageovln.policy.route_distance import (
    DEFAULT_RIDGE,
    FIT_HINT,
    RouteDistanceModel,
    check_target,
    target_m,
)


def _episodes(sources, dataset: str, split: str) -> list:
    episodes = [e for source in sources for e in load_episodes(source, dataset, split)]
    if len(episodes) < 2:
        raise DatasetError(f"{dataset} {split} of {[str(s) for s in sources]} holds {len(episodes)} episodes; "
                           "a route-distance model needs at least 2")
    return episodes


def fit_from_episodes(sources, dataset: str = "r2r", split: str = "train", target: str = "path_length",
                      ridge: float = DEFAULT_RIDGE) -> RouteDistanceModel:
    """The model of `target` over every episode of (`dataset`, `split`) under each root in `sources`."""
    check_target(target)
    episodes = _episodes(sources, dataset, split)
    model = RouteDistanceModel.fit([e.instruction_text for e in episodes], [target_m(e, target) for e in episodes],
                                   target, ridge)
    model.report.update({"sources": [str(s) for s in sources], "dataset": dataset, "split": split})
    return model


def held_out_report(model: RouteDistanceModel, sources, dataset: str, split: str) -> dict[str, Any]:
    """How `model` predicts its target on the episodes of (`dataset`, `split`) under `sources`:
    Pearson r of predicted and true distances, the mean |log(predicted / true)|, and the same for a
    constant prediction of the fitting episodes' geometric mean (the trivial baseline)."""
    episodes = _episodes(sources, dataset, split)
    true = np.array([target_m(e, model.target) for e in episodes])
    if np.any(true <= 0):
        raise DatasetError(f"{dataset} {split} of {[str(s) for s in sources]} has an episode whose {model.target} is 0")
    constant = model.report.get("geometric_mean_m")
    if constant is None:
        raise DatasetError(f"this route-distance model's report has no geometric_mean_m (the trivial baseline); "
                           f"{FIT_HINT}")
    predicted = np.array([model.predict(e.instruction_text) for e in episodes])
    return {"sources": [str(s) for s in sources], "dataset": dataset, "split": split, "episodes": len(episodes),
            "pearson_r": float(np.corrcoef(predicted, true)[0, 1]),
            "mean_abs_log_ratio": float(np.mean(np.abs(np.log(predicted / true)))),
            "constant_mean_abs_log_ratio": float(np.mean(np.abs(np.log(constant / true))))}
