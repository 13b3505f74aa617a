"""The shipped small checkpoint loads offline from the repository and drives the streaming agent."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from adageovln.policy import AdaGeoVLNPolicy, Agent

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "small"


def test_shipped_checkpoint_loads_and_acts_deterministically():
    assert (SHIPPED / "config.json").is_file(), f"{SHIPPED} is missing: the repository ships the small checkpoint"
    sizes = sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file())
    assert sizes < 30e6
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = AdaGeoVLNPolicy.from_pretrained(SHIPPED)
        config = json.loads((SHIPPED / "config.json").read_text())
        assert config["fusion"]["mapping"] == "hierarchical" and config["gfm_included"]
        assert policy.gfm is not None and not any(p.requires_grad for p in policy.gfm.parameters())
        rng = np.random.default_rng(0)
        frames = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(3)]
        runs = []
        for _ in range(2):
            agent = Agent(policy)
            agent.reset("Walk out of the bedroom and stop next to the green plant.")
            runs.append([agent.act(f) for f in frames])
        assert runs[0] == runs[1]
        assert all(len(a) == policy.processor.config.actions_per_call and set(a) <= {0, 1, 2, 3} for a in runs[0])
    finally:
        torch.set_num_threads(previous)
