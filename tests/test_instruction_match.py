"""The instruction-match loss: negatives from siblings and houses, the plan's draws, and SFT with
a match head (units, unsupervised negative actions, the head learning own from other)."""

from __future__ import annotations

import json

import pytest
import torch

from adageovln.data.annotations import Annotation
from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.errors import ConfigError
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.policy.batching import objective_units
from adageovln.training.instruction_match import MatchPlan, Negative, match_negatives, with_other_instruction
from adageovln.training.loop import LoopConfig
from adageovln.training.sft import SFTTask, sft_preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SOURCE, SIBLING = "train_0001_s0_r2r_000004", "train_0001_s0_r2r_1000004"


def _entry(tid: str, words: list[str], labels: list[int]) -> Annotation:
    return Annotation(tid, tid, words, [-1, *labels[:-1]], {"final_label": labels[-1]})


def test_negatives_come_from_the_sibling_after_the_parting_else_from_the_house():
    entries = [
        _entry(SOURCE, ["go to the kitchen"], [1, 1, 2, 1, 1, 0]),
        _entry(SIBLING, ["go to the bedroom"], [1, 1, 3, 3, 1, 0]),
        _entry("train_0001_s0_r2r_000007", ["go to the bath", "find the bath"], [1, 0]),
        _entry("train_0002_s0_r2r_000001", ["alone in its house"], [1, 0]),
        _entry("train_0001_s0_r2r_000007", ["go to the bath"], [2, 0]),  # a DAgger copy of path 7
    ]
    both = match_negatives(entries, "both", delay=1)
    assert both[0] == Negative(("go to the bedroom",), 3)  # labels part at frame 2, scored from 3
    assert both[1] == Negative(("go to the kitchen",), 3)
    assert both[2] == Negative(("go to the kitchen", "go to the bedroom"), 0)  # not its own copy's words
    assert both[3] is None and both[4] == both[2]
    siblings = match_negatives(entries, "siblings", delay=1)
    assert siblings[:2] == both[:2] and siblings[2:] == [None, None, None]
    scene = match_negatives(entries, "scene", delay=1)
    assert scene[0] == Negative(("go to the bedroom", "go to the bath", "find the bath"), 0)
    assert match_negatives(entries, "siblings", delay=4)[0] is None  # the parting + 4 is past the end
    with pytest.raises(ValueError, match="must be one of"):
        match_negatives(entries, "random", delay=1)
    with pytest.raises(ValueError, match="delay must be >= 0"):
        match_negatives(entries, "both", delay=-1)


def test_the_plan_draws_a_share_of_the_eligible_windows_deterministically():
    negatives = [Negative(("a", "b"), 3), None]
    windows = {0: (0, [0, 1, 2]), 1: (0, [3, 4, 5]), 2: (1, [0, 1, 2]), 3: (0, [2, 3, 4])}
    always = MatchPlan(negatives, windows.__getitem__, fraction=1.0, seed=0)
    assert always.draw(0, 5) is None  # every turn before the first scored frame
    assert always.draw(2, 5) is None  # no negative for that trajectory
    instruction, scored = always.draw(3, 5)
    assert instruction in ("a", "b") and scored == [0, 1, 1]
    half = MatchPlan(negatives, windows.__getitem__, fraction=0.5, seed=0)
    drawn = [half.draw(1, q) is not None for q in range(400)]
    assert 0.4 < sum(drawn) / 400 < 0.6 and drawn == [half.draw(1, q) is not None for q in range(400)]
    with pytest.raises(ValueError, match="fraction must be in"):
        MatchPlan(negatives, windows.__getitem__, fraction=0.0, seed=0)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Three synthetic trajectories of one house, each with its own instruction; the first two a
    path and its sibling whose labels part at frame 2."""
    root = tmp_path_factory.mktemp("match_data")
    write_synthetic(root, num_trajectories=3, frames=6, size=64)
    path = root / "annotations.json"
    entries = json.loads(path.read_text())
    for e, tid, words, actions in zip(entries, (SOURCE, SIBLING, "train_0001_s0_r2r_000009"),
                                      ("walk into the kitchen", "walk into the bedroom", "walk into the bathroom"),
                                      ([-1, 1, 1, 2, 1, 1], [-1, 1, 1, 3, 3, 1], [-1, 2, 1, 1, 3, 1]), strict=True):
        e.update(id=tid, instructions=[words], actions=actions)
    path.write_text(json.dumps(entries))
    return root


def _config(data, weight: float, negatives: str = "both"):
    config = sft_preset("tiny")
    config.data = str(data)
    config.fusion = {"scale_init": 0.5}
    config.processor = {"num_history": 1, "prompt_mode": "dialogue", "window_turns": 3}
    config.match_weight, config.match_fraction, config.match_negatives, config.match_delay = weight, 1.0, negatives, 0
    config.loop = LoopConfig(max_steps=2, global_batch=2, save_every=0, log_every=1)
    return config


def test_units_count_the_answers_and_both_copies_scored_turns(data):
    task = SFTTask(_config(data, weight=0.5))
    assert task.policy.match_head is not None and task.policy.config.match_head
    indices, positions = [0, 1, 3], [0, 1, 2]  # windows: source frames 0-2 and 3-5, sibling frames 3-5
    loss, hits = task.micro_loss(task.policy, indices, positions)
    answers = SFTTask(_config(data, weight=0.0)).units(indices, positions)
    scored = sum(sum(task.match.draw(task.index[i], p)[1]) for i, p in zip(indices, positions))
    assert scored == 1 + 3 + 3  # the source's first window scores frame 2 only (parting 2, delay 0)
    assert task.units(indices, positions) == pytest.approx(answers + 2 * 0.5 * scored)
    assert hits["accuracy#count"] == 9 and hits["match_accuracy#count"] == 2 * scored
    assert torch.isfinite(loss) and loss > 0


def test_a_micro_batch_without_a_negative_still_runs_the_head_without_a_gradient(data):
    task = SFTTask(_config(data, weight=1.0, negatives="siblings"))  # the third path has no sibling
    assert task.match.draw(task.index[4], 0) is None
    loss, hits = task.micro_loss(task.policy, [4], [0])
    loss.backward()
    grad = task.policy.match_head.weight.grad
    assert grad is not None and float(grad.abs().sum()) == 0.0  # in the graph (DDP needs it), no signal
    assert hits["match_accuracy#count"] == 0


def test_the_negative_copy_supervises_no_action_and_the_head_learns_own_from_other(data):
    task = SFTTask(_config(data, weight=1.0))
    policy = task.policy.train()
    own = task.samples.example(1, 0)  # the source's second window, frames 3-5
    other = with_other_instruction(own, "walk into the bedroom", [1, 1, 1])
    own["match"] = [1, 1, 1]
    batch = policy.make_batch([own, other])
    assert batch["match_targets"].tolist() == [1, 1, 1, 0, 0, 0]
    assert float(batch["label_weights"][1].sum()) == 0 and float(batch["label_weights"][0].sum()) > 0
    plain = float(policy({**batch, "match_weight": 0.0}).detach())
    weighted = (batch["labels"][0, 1:] != -100).float() * batch["label_weights"][0, 1:]
    assert float(objective_units({**batch, "match_weight": 0.0})) == pytest.approx(float(weighted.sum()))
    with_match = policy({**batch, "match_weight": 1.0})
    assert float(with_match.detach()) != pytest.approx(plain)
    with_match.backward()
    assert policy.match_head.weight.grad.abs().sum() > 0
    opt = torch.optim.AdamW(task.parameters(), lr=3e-3)
    for _ in range(30):
        opt.zero_grad()
        policy({**batch, "match_weight": 1.0}).backward()
        opt.step()
    logits = []
    hook = policy.match_head.register_forward_hook(lambda _m, _i, out: logits.append(out.detach()))
    with torch.no_grad():
        policy({**batch, "match_weight": 1.0})
    hook.remove()
    assert logits[0].argmax(dim=1).tolist() == [1, 1, 1, 0, 0, 0]


def test_the_match_head_round_trips_and_a_policy_without_it_loads(data, tmp_path):
    task = SFTTask(_config(data, weight=1.0))
    task.policy.save_pretrained(tmp_path / "with")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "with")
    assert torch.equal(loaded.match_head.weight, task.policy.match_head.weight)
    plain = SFTTask(_config(data, weight=0.0)).policy
    assert plain.match_head is None and not plain.config.match_head
    with pytest.raises(ValueError, match="no instruction-match head"):
        plain(plain.make_batch([{**task.samples.example(0, 0), "match": [1, 1, 1]}]) | {"match_weight": 1.0})


def test_a_match_loss_without_any_negative_is_one_clear_error(data, tmp_path):
    entries = json.loads((data / "annotations.json").read_text())[2:]  # the path alone in its house
    (tmp_path / "annotations.json").write_text(json.dumps(entries))
    (tmp_path / "images").symlink_to(data / "images")
    with pytest.raises(ConfigError, match="no trajectory has a negative"):
        SFTTask(_config(tmp_path, weight=1.0))
    with pytest.raises(ConfigError, match="match_weight must be >= 0"):
        SFTTask(_config(data, weight=-1.0))
