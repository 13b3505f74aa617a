"""Does a policy read its instruction, and where along a trajectory? (teacher-forced, held out)

For held-out samples at a given trajectory position, the policy is scored twice on the same
frames, geometry features and turn history: once with the sample's own instruction and once with
the instruction of another trajectory (the sample half the list away). A policy that follows the
instruction changes its action distribution and loses accuracy when the instruction is swapped;
one that has learned a route-independent habit ("walk through the next door") does neither.

Positions are grouped by window (dialogue mode: window w covers steps w·W .. (w+1)·W − 1, W =
`window_turns`; per-step mode: groups of 16 steps). Per group, over every turn of the samples:

- `l1`: the mean L1 distance between the two action distributions (0 = the instruction is
  ignored, 2 = disjoint);
- `l1_by_turn`: the same L1 per turn of the window (entry i: turn i, the (i+1)-th step of the
  window, over the samples that reach it), which shows how far into a window the words still
  reach the decision;
- `agree`: how often the two argmax actions agree;
- `accuracy` / `accuracy_swapped`, `action_ce` / `action_ce_swapped`: against the teacher's labels;
- with a sub-goal head, on trajectories with its target: `subgoal_accuracy` /
  `subgoal_accuracy_swapped` (where the route goes next depends on the instruction, so a head
  that reads it loses accuracy when the instruction is swapped; one that guesses from the frames
  does not).

Measured on the session-10 policy (`docs/training.md`, 48 samples per window): l1 0.34 in the
first window (0.82 on its first two turns, falling to 0.11 by turns 14-15) and 0.065-0.095 in
windows 1-3, where swapping the instruction costs almost no accuracy.
"""

from __future__ import annotations

from pathlib import Path

import torch

from adageovln.data.trajectories import Trajectories
from adageovln.policy.batching import example_turns
from adageovln.training.feature_cache import FeatureCache
from adageovln.training.sft import LogitsCapture, evenly_spaced_indices, turn_action_scores
from adageovln.training.step_samples import StepSamples, subgoal_target_of

STEP_GROUP = 16  # steps per group in per-step prompt mode


def instruction_reliance(policy, data: str | Path, cache: str | Path | None = None, groups: int = 4,
                         samples: int = 48, seed: int = 0) -> list[dict[str, float]]:
    """One dict per window group 0 .. `groups` − 1 that has samples (`samples` at most, spread
    evenly over the trajectories of `data` that reach it): `group`, `first_step`, `turns`, `l1`,
    `l1_by_turn`, `agree`, `accuracy`, `accuracy_swapped`, `action_ce`, `action_ce_swapped` (see the module doc).
    Needs at least two trajectories per group (the swapped instruction comes from another one)."""
    if groups < 1 or samples < 2:
        raise ValueError(f"instruction_reliance needs groups >= 1 and samples >= 2, got {groups} and {samples}")
    trajectories = Trajectories(data)
    target = subgoal_target_of(policy, trajectories)
    held_out = StepSamples(trajectories, policy, FeatureCache(cache) if cache else None, seed=seed, subgoals=target)
    dialogue = policy.processor.config.prompt_mode == "dialogue"
    width = policy.processor.config.window_turns if dialogue else STEP_GROUP
    first_tokens = torch.tensor([p[0] for p in policy.processor.action_pieces(0)])
    capture = LogitsCapture(policy.vlm.lm_head)
    subgoal_capture = LogitsCapture(policy.subgoal_head) if target is not None else None
    was_training = policy.training
    policy.eval()
    results = []
    try:
        with torch.no_grad():
            for group in range(groups):
                first_step = group * width
                members = [i for i, (_, t) in enumerate(held_out.index) if t == first_step]
                members = [members[k] for k in evenly_spaced_indices(len(members), samples)]
                if len(members) < 2:
                    continue
                own, swapped, targets, turn_of = [], [], [], []
                subgoals: dict[str, list] = {"own": [], "swapped": [], "target": []}
                for k, index in enumerate(members):
                    example = held_out.example(index, index)
                    donor = held_out.instruction(members[(k + len(members) // 2) % len(members)], index)
                    for scores, name, instruction in ((own, "own", example["instruction"]), (swapped, "swapped", donor)):
                        batch = policy.make_batch([{**example, "instruction": instruction}])
                        policy(batch)
                        scores.append(turn_action_scores(capture.logits, batch["answer_turns"], first_tokens).cpu())
                        if subgoal_capture is not None:
                            subgoals[name].append(subgoal_capture.logits.argmax(dim=1).cpu())
                    turns = example_turns(example)
                    targets.extend(t[0] for t in turns)
                    turn_of.extend(range(len(turns)))
                    subgoals["target"].extend(example.get("subgoals", []))
                row = {"group": group, "first_step": first_step,
                       **_compare(torch.cat(own), torch.cat(swapped), torch.tensor(targets), torch.tensor(turn_of))}
                if subgoal_capture is not None:
                    row.update(_subgoal_hits(torch.cat(subgoals["own"]), torch.cat(subgoals["swapped"]),
                                             torch.tensor(subgoals["target"])))
                results.append(row)
    finally:
        capture.close()
        if subgoal_capture is not None:
            subgoal_capture.close()
        policy.train(was_training)
    return results


def _subgoal_hits(own: torch.Tensor, swapped: torch.Tensor, target: torch.Tensor) -> dict[str, float]:
    """Sub-goal accuracy with the own and the swapped instruction (`[N]` argmax classes, `target
    [N]`, -100 = no target); empty when no turn has a target."""
    has = target >= 0
    if not bool(has.any()):
        return {}
    return {"subgoal_accuracy": float((own[has] == target[has]).float().mean()),
            "subgoal_accuracy_swapped": float((swapped[has] == target[has]).float().mean())}


def _compare(own: torch.Tensor, swapped: torch.Tensor, target: torch.Tensor, turn_of: torch.Tensor) -> dict:
    """`own` / `swapped` `[N, 4]` action scores of the same turns, `target [N]` their labels,
    `turn_of [N]` each turn's index in its window."""
    p, q = own.softmax(dim=1), swapped.softmax(dim=1)
    l1 = (p - q).abs().sum(dim=1)
    ce = torch.nn.functional.cross_entropy
    return {
        "turns": float(len(target)),
        "l1": float(l1.mean()),
        "l1_by_turn": [float(l1[turn_of == i].mean()) for i in range(int(turn_of.max()) + 1)],
        "agree": float((own.argmax(dim=1) == swapped.argmax(dim=1)).float().mean()),
        "accuracy": float((own.argmax(dim=1) == target).float().mean()),
        "accuracy_swapped": float((swapped.argmax(dim=1) == target).float().mean()),
        "action_ce": float(ce(own.double(), target)),
        "action_ce_swapped": float(ce(swapped.double(), target)),
    }
