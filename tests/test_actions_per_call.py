"""Dialogue windows of k > 1 actions per turn (StreamVLN's k = 4): a turn shows every k-th frame and
answers k actions, the frames between are streamed through the GFM only (`Agent.observe`), and the
training windows give the streaming Agent's per-turn logits."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dialogue_support import teacher_forced_scores

from adageovln.constants import STOP
from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import Trajectories
from adageovln.evaluation.rollouts import chunked
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.policy.processor import sample_history
from adageovln.training.sft import STEP_HINT_TEMPLATE, SFTTask, build_policy, sft_preset
from adageovln.training.step_samples import StepSamples

pytestmark = pytest.mark.usefixtures("one_torch_thread")

K = 2
WINDOW = 3  # turns: a window spans WINDOW * K = 6 frames
MEMORY = 2
INSTRUCTION = "walk to the sofa and stop."


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("chunk_data")
    write_synthetic(root, num_trajectories=2, frames=11, size=64)
    return root


def _policy(seed=0, k=K, **processor):
    torch.manual_seed(seed)
    return AdaGeoVLNPolicy.from_preset(
        "tiny", processor={"prompt_mode": "dialogue", "window_turns": WINDOW, "num_history": MEMORY,
                           "actions_per_call": k, **processor},
        fusion={"scale_init": 0.5}, corpus=[INSTRUCTION],
    ).eval()


def _drive(policy, rgb, retention="full", **kwargs):
    """The Agent over every frame of `rgb`: a call at each k-th frame, the others observed.
    Returns the agent, each call's k actions and each call's first-token logits `[calls, 4]`."""
    k = policy.processor.config.actions_per_call
    agent = Agent(policy, retention, **kwargs)
    agent.reset(INSTRUCTION)
    chunks = []
    for f, frame in enumerate(rgb):
        if f % k:
            agent.observe(np.ascontiguousarray(frame))
        else:
            chunks.append(agent.act(np.ascontiguousarray(frame)))
    return agent, chunks, torch.stack([d.first_logits for d in agent.decisions])


def _examples_as_driven(samples, agent, chunks):
    """Trajectory 0's window examples with the agent's chunks as answers and its GFM features."""
    k = samples.processor.config.actions_per_call
    geometry = {d: torch.stack([f[d] for f in agent.features]) for d in agent.fusion_depths}
    examples = []
    for i in range(len(samples)):
        j, frames = samples.turn_frames(i)
        if j:
            continue
        ex = samples.example(i, position=0)
        shown = [*sample_history(frames[0], MEMORY), *frames]
        ex["geometry"] = {d: geometry[d][shown] for d in geometry}
        ex["turns"] = [chunks[f // k] for f in frames]
        ex["instruction"] = INSTRUCTION
        examples.append(ex)
    return examples


def test_a_window_of_k_action_turns_shows_every_kth_frame_and_its_next_k_labels(data):
    trajectories = Trajectories(data)
    samples = StepSamples(trajectories, _policy())
    assert len(samples) == 4  # two 11-frame trajectories, windows at frames 0 and 6
    assert [samples.turn_frames(i) for i in range(2)] == [(0, [0, 2, 4]), (0, [6, 8, 10])]
    labels = list(trajectories.entries[0].step_labels())
    assert samples.turns(0) == [labels[0:2], labels[2:4], labels[4:6]]
    assert samples.turns(1) == [labels[6:8], labels[8:10], [labels[10], STOP]]  # STOP past the end
    example = samples.example(1, position=0)
    assert example["start_step"] == 6 and example["num_history"] == MEMORY
    patches = samples.processor.preprocess(np.zeros((64, 64, 3), np.uint8))[1].shape[0]
    assert example["pixel_values"].shape[0] == (MEMORY + 3) * patches
    for d, g in example["geometry"].items():
        assert g.shape[0] == MEMORY + 3, d
    # a turn's answer is k actions; the step hints name each turn's own frame
    hinted = _policy(step_template=STEP_HINT_TEMPLATE).processor
    ids, owner, _ = hinted.encode_dialogue(INSTRUCTION, 0, [[1, 1], [2, 1]], start_step=6)
    text = hinted.tokenizer.decode(ids)
    assert " Step 6." in text and " Step 8." in text and " Step 7." not in text
    assert sum(o == 1 for o in owner) == len(hinted.encode_actions([2, 1]))


@pytest.mark.parametrize("retention,processor", [("full", {}), ("full", {"step_template": STEP_HINT_TEMPLATE}),
                                                 ("navigation", {})])
def test_training_windows_of_k_actions_give_the_agents_per_turn_logits(data, tmp_path, retention, processor):
    kwargs = {}
    if retention == "navigation":
        write_synthetic(tmp_path / "long", num_trajectories=1, frames=44, size=64)
        trajectories = Trajectories(tmp_path / "long")
        kwargs = {"retention_kwargs": {"budgets": "900K"}}
    else:
        trajectories = Trajectories(data)
    rgb = trajectories.rgb(0, list(range(trajectories.entries[0].num_frames)))
    policy = _policy(seed=1, **processor)
    agent, chunks, logits = _drive(policy, rgb, retention, **kwargs)
    assert all(len(c) == K for c in chunks) and len(chunks) == -(-len(rgb) // K)
    assert [s.step for s in agent.stats] == list(range(0, len(rgb), K))
    assert len(agent.features) == len(rgb)  # every frame went through the GFM
    samples = StepSamples(trajectories, policy)
    examples = _examples_as_driven(samples, agent, chunks)
    if retention == "full":  # the sample builder streams the GFM over every frame as the Agent did
        for ex, built in zip(examples, [samples.example(i, 0) for i in range(len(examples))], strict=True):
            for d in ex["geometry"]:
                assert torch.allclose(ex["geometry"][d], built["geometry"][d], atol=1e-5)
    scores = teacher_forced_scores(policy, examples)
    assert scores.shape == logits.shape
    assert torch.allclose(scores, logits, atol=1e-4), (scores - logits).abs().max()
    if retention == "navigation":
        full_agent, _, _ = _drive(policy, rgb)
        assert not torch.allclose(agent.features[-1][23], full_agent.features[-1][23], atol=1e-4)


def test_the_agent_with_or_without_its_cache_and_the_windows_restart_every_k_times_w_frames(data):
    rgb = Trajectories(data).rgb(1, list(range(11)))
    policy = _policy(seed=2)
    cached, chunks, logits = _drive(policy, rgb)
    _, again, recomputed = _drive(policy, rgb, reuse_history=False)
    assert chunks == again and torch.allclose(logits, recomputed, atol=1e-4)
    assert [s.history_frames for s in cached.stats] == [0, 0, 0, MEMORY, MEMORY, MEMORY]
    tokens = [s.prompt_tokens for s in cached.stats]
    assert tokens[1] > tokens[0] and tokens[3] < tokens[2]  # the window grows, then restarts at frame 6


def test_calls_and_observations_must_alternate_as_the_policy_answers():
    frame = np.zeros((64, 64, 3), np.uint8)
    agent = Agent(_policy(seed=3), "full")
    with pytest.raises(RuntimeError, match="before Agent.reset"):
        agent.observe(frame)
    agent.reset(INSTRUCTION)
    with pytest.raises(ValueError, match="call's"):
        agent.observe(frame)  # frame 0 is a call's
    agent.act(frame)
    with pytest.raises(ValueError, match="Agent.observe"):
        agent.act(frame)  # frame 1 lies between calls
    agent.observe(frame)
    agent.act(frame)
    one = Agent(_policy(seed=3, k=1), "full")
    one.reset(INSTRUCTION)
    one.act(frame)
    with pytest.raises(ValueError, match="call's"):
        one.observe(frame)  # one action per call: no frame lies between calls


def test_chunked_shows_the_frames_between_calls_to_observe():
    calls, seen = [], []

    def call(obs):
        calls.append(obs)
        return [1, 2, 3]

    act = chunked(call, observe=seen.append)
    assert [act(obs, {}) for obs in range(7)] == [1, 2, 3, 1, 2, 3, 1]
    assert calls == [0, 3, 6] and seen == [1, 2, 4, 5]


def test_sft_trains_k_action_windows_and_an_init_policy_switches_to_them(data, tmp_path):
    config = sft_preset("tiny")
    config.data = str(data)
    config.processor = {"prompt_mode": "dialogue", "window_turns": WINDOW, "num_history": MEMORY, "actions_per_call": K}
    task = SFTTask(config)
    assert task.num_samples() == 4 and task.policy.processor.config.actions_per_call == K
    assert sum(len(task.samples.turns(i)) for i in range(4)) == 12  # frames 0, 2, ..., 10 of each
    source = _policy(seed=4, k=1)
    source.save_pretrained(tmp_path / "one")
    config.init, config.init_processor = str(tmp_path / "one"), {"actions_per_call": 4}
    policy = build_policy(config, [])
    assert policy.processor.config.actions_per_call == 4 and policy.processor.config.window_turns == WINDOW
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), source.state_dict().values()))


def test_the_train_command_gives_an_init_policy_its_k_and_window(monkeypatch, tmp_path):
    from adageovln.cli import main
    from adageovln.training import sft

    seen = {}
    monkeypatch.setattr(sft, "train_policy", lambda config, out, **kwargs: seen.setdefault("config", config))
    assert main(["train", "--init", str(tmp_path / "ckpt"), "--data", str(tmp_path), "--out", str(tmp_path / "run"),
                 "--actions-per-call", "4", "--window-turns", "8", "--num-history", "0"]) == 0
    config = seen["config"]
    assert config.init_processor == {"actions_per_call": 4, "window_turns": 8, "num_history": 0}
    assert config.processor["actions_per_call"] == 4 and config.processor["window_turns"] == 8
