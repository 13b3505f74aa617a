"""How well the signals a policy computes at each call rank the goal on its own walk.

A STOP rule can only be as good as the signal it reads. Per call of an evaluation in the built-in
world, two facts of the walk say whether STOP would be right there: the agent stands within the
success radius of the goal (`distance_to_goal` < 3 m at the call's step), and it sees the
instruction's goal landmark within `max_distance` m (`envs.world.goal_view.GoalView`: what a STOP
that reads the view could know). `signal_aucs` ranks every call of every episode by each signal
the records hold and scores how well it tells those calls from the rest (ROC AUC, 0.5 = no
information):

- `p_stop`: P(STOP) over the actions' first tokens, recorded by every evaluation;
- `p_goal_view`: for a policy with a `goal_view` sub-goal head, the head's probability that the
  frame sees the goal landmark (`subgoal_probs[1]`), what it was trained to tell;
- `p_near`: for a policy with a goal-distance head (`distance`), its probability that the goal is
  within the success radius (`envs.world.subgoals.near_goal_probability` of `subgoal_probs`).

Any run serves (one that stops has fewer calls near its end than a never-stopping one); the
episodes' walks decide which calls are positive, so two policies are compared on their own walks.
"""

from __future__ import annotations

from typing import Any

import torch

from adageovln.constants import SUCCESS_DISTANCE


def rank_auc(score: torch.Tensor, positive: torch.Tensor) -> float | None:
    """The ROC AUC of `score [N]` for telling the `positive [N]` (bool) samples from the rest
    (Mann-Whitney with tied scores at their mean rank; 0.5 = no information), None when either
    side is empty."""
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    values, order = score.double().sort()
    _, group, counts = torch.unique_consecutive(values, return_inverse=True, return_counts=True)
    mean_rank = torch.cumsum(counts, 0).double() - (counts.double() - 1) / 2  # 1-based, per tie group
    ranks = torch.empty(len(score), dtype=torch.float64)
    ranks[order] = mean_rank[group]
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def call_facts(record: dict[str, Any], view, max_distance: float, hfov_deg: float) -> dict[str, list[bool]]:
    """Per call of `record`: `within_radius` (closer to the goal than the success radius at the
    call's step) and `sees_goal` (`view`, the episode's `GoalView`, sees its landmark within
    `max_distance` m)."""
    steps, positions, headings = record["agent_call_steps"], record["positions"], record["headings"]
    distances = record["distance_to_goal"]
    return {"within_radius": [float(distances[s]) < SUCCESS_DISTANCE for s in steps],
            "sees_goal": [view.sees(positions[s], headings[s], max_distance, hfov_deg) for s in steps]}


def call_signals(record: dict[str, Any]) -> dict[str, list[float]]:
    """The per-call signals `record` holds: `p_stop`, `p_goal_view` for a goal_view head and
    `p_near` for a goal-distance head."""
    from adageovln.envs.world.subgoals import near_goal_probability

    signals = {"p_stop": [float(p) for p in record["p_stop"]]}
    if record.get("subgoal_target") == "goal_view":
        signals["p_goal_view"] = [float(p[1]) for p in record["subgoal_probs"]]
    if record.get("subgoal_target") == "distance":
        signals["p_near"] = near_goal_probability(torch.tensor(record["subgoal_probs"], dtype=torch.float64)).tolist()
    return signals


def signal_aucs(records: list[dict[str, Any]], views: list, max_distance: float, hfov_deg: float) -> dict[str, Any]:
    """The AUC of every signal the records share (`call_signals`) for each fact of `call_facts`,
    over all their calls: `{"calls": N, "positives": {fact: n}, "auc": {signal: {fact: AUC or None}}}`
    (None where a fact has no positive or no negative call)."""
    if not records or len(views) != len(records):
        raise ValueError(f"signal_aucs needs one GoalView per record, got {len(views)} for {len(records)}")
    facts: dict[str, list[bool]] = {}
    signals: dict[str, list[float]] = {}
    shared = set.intersection(*(set(call_signals(r)) for r in records))
    for record, view in zip(records, views, strict=True):
        for name, values in call_facts(record, view, max_distance, hfov_deg).items():
            facts.setdefault(name, []).extend(values)
        for name, values in call_signals(record).items():
            if name in shared:
                signals.setdefault(name, []).extend(values)
    truth = {name: torch.tensor(values) for name, values in facts.items()}
    return {"calls": len(truth["within_radius"]), "max_distance": max_distance,
            "positives": {name: int(t.sum()) for name, t in truth.items()},
            "auc": {signal: {name: rank_auc(torch.tensor(values, dtype=torch.float64), t) for name, t in truth.items()}
                    for signal, values in sorted(signals.items())}}
