"""How each episode ended: the split of failures that SR, OS and NE only show together.

An episode record (`evaluation.results`) carries its metrics (`success`, `oracle_success`: the
run's success distance was reached at some step), whether the policy answered STOP (`stop`) and
whether the runner forced it (`forced_stop`; `stop` is then False). From those every episode
falls in exactly one class:

- `success`: it stopped within the success distance;
- `stopped_after_passing`: it came within the success distance, then stopped outside it
  (the goal was reached and left: a late or missed stop);
- `passed_never_stopped`: it came within the success distance and never stopped (ran to the
  step limit: the goal was not recognised);
- `stopped_short`: it stopped without ever coming within the success distance (a false STOP);
- `never_near`: it never came within the success distance and never stopped (lost).

A forced STOP is the runner's, not the policy's, so it counts as "never stopped" here; a forced
STOP inside the success distance is still a success, as in the metrics. A non-finite metric (a
simulator without a geodesic) counts as not reached.
"""

from __future__ import annotations

from typing import Any

OUTCOMES = ("success", "stopped_after_passing", "passed_never_stopped", "stopped_short", "never_near")

OUTCOME_LABELS = {
    "success": "stopped within the success distance",
    "stopped_after_passing": "came within it, stopped outside it",
    "passed_never_stopped": "came within it, never stopped",
    "stopped_short": "stopped, never came within it",
    "never_near": "never came within it, never stopped",
}


def episode_outcome(record: dict[str, Any]) -> str:
    """The class of one episode record (one of `OUTCOMES`)."""
    metrics = record["metrics"]
    if metrics["success"] >= 0.5:
        return "success"
    if metrics["oracle_success"] >= 0.5:
        return "stopped_after_passing" if record["stop"] else "passed_never_stopped"
    return "stopped_short" if record["stop"] else "never_near"


def outcome_counts(records: list[dict[str, Any]]) -> dict[str, int]:
    """Episodes per class, every class present (0 when none): {outcome: count}."""
    counts = dict.fromkeys(OUTCOMES, 0)
    for record in records:
        counts[episode_outcome(record)] += 1
    return counts


def outcome_line(counts: dict[str, int]) -> str:
    """One printable line: each class's count and share of the episodes."""
    total = sum(counts.values())
    if not total:
        return "episode outcomes: no episodes"
    parts = [f"{OUTCOME_LABELS[name]} {counts[name]} ({100.0 * counts[name] / total:.0f}%)" for name in OUTCOMES]
    return "episode outcomes: " + "; ".join(parts)
