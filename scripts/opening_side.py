"""Does a policy's first decision follow the side its instruction opens with? (issue 17, session 23)

    python scripts/opening_side.py --policy checkpoints/small [--data runs/traj_v5_rtd/val_unseen] [--out F.json]

For every trajectory of `--data` whose first instruction's first sentence names exactly one side
("Bear left and ...", "Make a right."), the streaming Agent decides step 0 on the trajectory's first
frame twice: with the instruction as written and with every "left" and "right" in it swapped.
Reported: how often the oracle's first turn goes the named way, how often the policy's preference
between TURN_LEFT and TURN_RIGHT (their probabilities at step 0) follows the word, how often it
flips with the swapped words, and the mean shift of P(left) − P(right) toward the word (at most 2).
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np
import torch

from adageovln.constants import TURN_LEFT, TURN_RIGHT
from adageovln.data.trajectories import Trajectories
from adageovln.policy import AdaGeoVLNPolicy, Agent

_SIDE = re.compile(r"\b(left|right)\b")
_OTHER = {"left": "right", "right": "left"}


def opening_side(text: str) -> str | None:
    """The one side ("left" / "right") the first sentence of `text` names, else None."""
    sides = set(_SIDE.findall(text.split(".")[0].lower()))
    return sides.pop() if len(sides) == 1 else None


def left_minus_right(policy, instruction: str, frame: np.ndarray) -> float:
    """P(TURN_LEFT) − P(TURN_RIGHT) of the Agent's step-0 decision on `frame` (uint8 [H, W, 3])."""
    agent = Agent(policy)
    agent.reset(instruction)
    agent.act(frame)
    probs = torch.softmax(agent.decisions[-1].first_logits, -1)
    return float(probs[TURN_LEFT] - probs[TURN_RIGHT])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", required=True, help="policy checkpoint folder")
    parser.add_argument("--data", default="runs/traj_v5_rtd/val_unseen", help="trajectory root (oracle trajectories)")
    parser.add_argument("--out", help="write the numbers as JSON here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = AdaGeoVLNPolicy.from_pretrained(args.policy).eval()
    trajectories = Trajectories(args.data)
    rows = []
    for j, entry in enumerate(trajectories.entries):
        text = entry.instructions[0]
        side = opening_side(text)
        if side is None:
            continue
        frame = np.ascontiguousarray(trajectories.rgb(j, [0])[0])
        toward = 1.0 if side == "left" else -1.0  # the sign of P(left) - P(right) that follows the word
        as_written = toward * left_minus_right(policy, text, frame)
        swapped = toward * left_minus_right(policy, _SIDE.sub(lambda m: _OTHER[m.group(0)], text), frame)
        first_turn = next((a for a in entry.actions if a in (TURN_LEFT, TURN_RIGHT)), None)
        oracle_follows = None if first_turn is None else first_turn == (TURN_LEFT if side == "left" else TURN_RIGHT)
        rows.append((as_written, swapped, oracle_follows))
    if not rows:
        raise SystemExit(f"no trajectory of {args.data} opens its first instruction with one side")
    written, swapped, oracle = (np.array([r[i] for r in rows if r[i] is not None], dtype=float) for i in range(3))
    result = {"policy": args.policy, "data": args.data, "trajectories": len(rows),
              "oracle_first_turn_follows": float(oracle.mean()), "policy_follows": float((written > 0).mean()),
              "policy_flips_when_swapped": float(((written > 0) != (swapped > 0)).mean()),
              "mean_shift_toward_word": float((written - swapped).mean())}
    print(f"{result['trajectories']} trajectories open with one side; the oracle's first turn goes that way in "
          f"{result['oracle_first_turn_follows']:.2f}; the policy's step-0 preference follows the word in "
          f"{result['policy_follows']:.2f} and flips with the words swapped in {result['policy_flips_when_swapped']:.2f}; "
          f"mean shift of P(left) - P(right) toward the word {result['mean_shift_toward_word']:+.3f} (at most 2)")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
