"""The instruction-swap diagnostic: does a policy's action depend on its instruction, window by window?"""

from __future__ import annotations

import json

import pytest
import torch

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.policy import AdaGeoVLNPolicy
from adageovln.training.instruction_reliance import instruction_reliance

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _policy(corpus):
    torch.manual_seed(0)
    return AdaGeoVLNPolicy.from_preset(
        "tiny", processor={"prompt_mode": "dialogue", "window_turns": 4, "num_history": 1},
        fusion={"scale_init": 0.5}, corpus=corpus,
    )


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("reliance")
    write_synthetic(root, num_trajectories=4, frames=9, size=64)
    return root


def test_swapping_instructions_moves_a_policy_that_reads_them(data):
    from adageovln.data.synthetic_trajectories import INSTRUCTIONS

    groups = instruction_reliance(_policy(list(INSTRUCTIONS)), data, groups=3, samples=4)
    assert [g["group"] for g in groups] == [0, 1, 2] and [g["first_step"] for g in groups] == [0, 4, 8]
    assert [g["turns"] for g in groups] == [16.0, 16.0, 4.0]  # 4 trajectories × (4, 4, 1) turns
    assert all(0 < g["l1"] <= 2 for g in groups)
    # per turn of the window: 4 turns in the full windows, 1 in the last; every sample has every
    # turn of a full window, so the per-turn means average to the window's mean
    assert [len(g["l1_by_turn"]) for g in groups] == [4, 4, 1]
    for g in groups:
        assert sum(g["l1_by_turn"]) / len(g["l1_by_turn"]) == pytest.approx(g["l1"], rel=1e-6)
        assert all(0 < v <= 2 for v in g["l1_by_turn"])
    assert all(0 <= g["agree"] <= 1 and 0 <= g["accuracy"] <= 1 for g in groups)


def test_identical_instructions_give_no_effect(data, tmp_path):
    # every trajectory with the same instruction: the swap changes nothing, exactly
    annotations = json.loads((data / "annotations.json").read_text())
    for entry in annotations:
        entry["instructions"] = ["Walk past the sofa and stop at the door."]
        entry["subgoal_rooms"] = [i % 3 for i in range(len(entry["actions"]))]
    same = tmp_path / "same"
    same.mkdir()
    (same / "annotations.json").write_text(json.dumps(annotations))
    (same / "images").symlink_to(data / "images")
    policy = _policy(["Walk past the sofa and stop at the door."])
    policy.add_subgoal_head(3)  # the sub-goal head is scored both ways too
    groups = instruction_reliance(policy, same, groups=2, samples=4)
    for g in groups:
        assert g["l1"] == 0.0 and g["agree"] == 1.0 and set(g["l1_by_turn"]) == {0.0}
        assert g["accuracy"] == g["accuracy_swapped"] and g["action_ce"] == g["action_ce_swapped"]
        assert 0 <= g["subgoal_accuracy"] == g["subgoal_accuracy_swapped"] <= 1
    assert "subgoal_accuracy" not in instruction_reliance(_policy(["x"]), data, groups=1, samples=4)[0]


def test_needs_two_samples_and_a_group():
    with pytest.raises(ValueError, match="groups >= 1 and samples >= 2"):
        instruction_reliance(None, "unused", groups=0)


def test_validate_sft_prints_and_writes_the_turn_profile(data, tmp_path, capsys):
    from adageovln.cli import main
    from adageovln.data.synthetic_trajectories import INSTRUCTIONS

    _policy(list(INSTRUCTIONS)).save_pretrained(tmp_path / "p")
    out = tmp_path / "v.json"
    assert main(["validate-sft", "--policy", str(tmp_path / "p"), "--data", str(data), "--max-samples", "4",
                 "--instruction-swap", "4", "--out", str(out)]) == 0
    groups = json.loads(out.read_text())["instruction_swap"]
    printed = capsys.readouterr().out
    for g in groups:
        assert f"window {g['group']} L1 by turn: " + " ".join(f"{v:.3f}" for v in g["l1_by_turn"]) in printed


def test_validate_sft_scores_shorter_windows_and_refuses_a_bad_length(data, tmp_path, capsys):
    from adageovln.cli import main

    _policy(["x"]).save_pretrained(tmp_path / "p")
    out = tmp_path / "v.json"
    assert main(["validate-sft", "--policy", str(tmp_path / "p"), "--data", str(data), "--max-samples", "4",
                 "--instruction-swap", "4", "--window-turns", "2", "--out", str(out)]) == 0
    groups = json.loads(out.read_text())["instruction_swap"]
    assert [g["first_step"] for g in groups] == [0, 2, 4, 6] and {len(g["l1_by_turn"]) for g in groups} == {2}
    assert main(["validate-sft", "--policy", str(tmp_path / "p"), "--data", str(data), "--window-turns", "0"]) == 2
    assert "window_turns must be >= 1" in capsys.readouterr().err
