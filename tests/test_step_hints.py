"""Step hints (issue 17, session 23): every turn's query says its frame's index in the episode, the
training windows and the streaming Agent write the same one, and an `init` policy can be switched
to them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dialogue_support import teacher_forced_scores

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import Trajectories
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.policy.processor import ProcessorConfig
from adageovln.training.loop import LoopConfig
from adageovln.training.sft import STEP_HINT_TEMPLATE, SFTTask, sft_preset, train_policy
from adageovln.training.step_samples import StepSamples

pytestmark = pytest.mark.usefixtures("one_torch_thread")

WINDOW = 4
INSTRUCTION = "walk to the sofa and stop."


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("step_hint_data")
    write_synthetic(root, num_trajectories=2, frames=11, size=64)
    return root


def _policy(prompt_mode="dialogue", seed=0, text_layers="hybrid"):
    torch.manual_seed(seed)
    return AdaGeoVLNPolicy.from_preset(
        "tiny", processor={"prompt_mode": prompt_mode, "window_turns": WINDOW, "num_history": 2,
                           "step_template": STEP_HINT_TEMPLATE},
        fusion={"scale_init": 0.5}, corpus=[INSTRUCTION], text_layers=text_layers,
    ).eval()


def test_each_turn_ends_with_its_frames_index_and_bad_input_is_refused():
    processor = _policy().processor
    hint = processor.tokenizer.encode(" Step 17.")
    assert processor.step_hint_ids(17) == hint and processor.step_hint_ids(18) != hint
    _, after = processor.turn_query_parts(first=False, step=17)
    assert after[: len(hint)] == hint and processor.tokenizer.decode(after[len(hint):]).startswith("<|im_end|>")
    ids, owner, _ = processor.encode_dialogue(INSTRUCTION, 1, [[1], [2], [0]], start_step=16)
    expected = processor.window_prefix(INSTRUCTION, 1)
    for i, action in enumerate((1, 2, 0)):
        expected += processor.turn_query(first=i == 0, step=16 + i) + processor.shown_answer([action])
    assert ids == expected and len(owner) == len(ids)
    assert processor.tokenizer.decode(ids).count(" Step 1") == 3  # 16, 17, 18
    prompt = processor.encode_prompt(INSTRUCTION, 1, step=5)
    assert prompt.input_ids.tolist() == processor.window_prefix(INSTRUCTION, 1) + processor.turn_query(True, step=5)
    with pytest.raises(ValueError, match="start_step"):
        processor.encode_dialogue(INSTRUCTION, 1, [[1]])
    with pytest.raises(ValueError, match="frame index"):
        processor.turn_query(True)
    with pytest.raises(ValueError, match="writes no step hints"):
        AdaGeoVLNPolicy.from_preset("tiny", corpus=[INSTRUCTION]).processor.turn_query(True, step=3)
    with pytest.raises(ValueError, match="one '\\{step\\}'"):
        ProcessorConfig(step_template=" Step.")


@pytest.mark.parametrize("reuse_history", [True, False])
def test_training_windows_with_step_hints_give_the_agents_per_turn_logits(data, reuse_history):
    policy = _policy(seed=1)
    trajectories = Trajectories(data)
    rgb = trajectories.rgb(0, list(range(trajectories.entries[0].num_frames)))
    agent = Agent(policy, "full", reuse_history=reuse_history)
    agent.reset(INSTRUCTION)
    actions = [agent.act(np.ascontiguousarray(f))[0] for f in rgb]
    logits = torch.stack([d.first_logits for d in agent.decisions])
    samples = StepSamples(trajectories, policy)
    built = [samples.example(i, position=0) for i in range(3)]
    assert [ex["start_step"] for ex in built] == [0, WINDOW, 2 * WINDOW]
    for ex in built:
        ex["turns"] = [[a] for a in actions[ex["start_step"] : ex["start_step"] + WINDOW]]
        ex["instruction"] = INSTRUCTION
    scores = teacher_forced_scores(policy, built)
    assert torch.allclose(scores, logits, atol=1e-4), (scores - logits).abs().max()
    # the hint is read: the same windows told other steps decide otherwise
    shifted = teacher_forced_scores(policy, [{**ex, "start_step": ex["start_step"] + 40} for ex in built])
    assert not torch.allclose(shifted, scores, atol=1e-4)


def test_per_step_prompts_with_step_hints_give_the_agents_logits(data):
    policy = _policy("per_step", seed=2)
    trajectories = Trajectories(data)
    rgb = trajectories.rgb(1, list(range(7)))
    agent = Agent(policy, "full")
    agent.reset(INSTRUCTION)
    for frame in rgb:
        agent.act(np.ascontiguousarray(frame))
    logits = torch.stack([d.first_logits for d in agent.decisions])
    samples = StepSamples(trajectories, policy)
    first = trajectories.entries[0].num_frames  # trajectory 1's samples follow trajectory 0's
    examples = [{**samples.example(first + t, position=0), "instruction": INSTRUCTION} for t in range(7)]
    assert [ex["start_step"] for ex in examples] == list(range(7))
    assert torch.allclose(teacher_forced_scores(policy, examples), logits, atol=1e-4)


def test_an_init_policy_is_switched_to_step_hints(data, tmp_path):
    config = sft_preset("tiny")
    config.data = str(data)
    config.fusion = {"scale_init": 0.5}
    config.processor = {"num_history": 2, "prompt_mode": "dialogue", "window_turns": WINDOW}
    config.loop = LoopConfig(max_steps=1, global_batch=2, save_every=0, log_every=1)
    task, _ = train_policy(config, tmp_path / "plain", log=lambda m: None)
    assert not task.policy.processor.step_hints
    config.init, config.step_hints = str(tmp_path / "plain" / "final"), True
    switched = SFTTask(config).policy.processor
    assert switched.step_hints and switched.config.step_template == STEP_HINT_TEMPLATE
    assert switched.config.window_turns == WINDOW  # the rest of the init processor is kept
