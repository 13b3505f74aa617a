"""Streaming dialogue windows: the training path's per-turn logits are the streaming Agent's."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dialogue_support import teacher_forced_scores

from adageovln.data.synthetic_trajectories import write_synthetic
from adageovln.data.trajectories import Trajectories
from adageovln.errors import ConfigError
from adageovln.policy import AdaGeoVLNPolicy, Agent
from adageovln.policy.processor import sample_history
from adageovln.training.sft import SFTTask, sft_preset
from adageovln.training.step_samples import StepSamples

pytestmark = pytest.mark.usefixtures("one_torch_thread")

WINDOW = 4
MEMORY = 2


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("dialogue_data")
    write_synthetic(root, num_trajectories=2, frames=11, size=64)
    return root


def _policy(seed=0, answer_history="shown", text_layers="hybrid", turn_style="chat", memory=MEMORY):
    torch.manual_seed(seed)
    return AdaGeoVLNPolicy.from_preset(
        "tiny", processor={"prompt_mode": "dialogue", "window_turns": WINDOW, "num_history": memory,
                           "answer_history": answer_history, "turn_style": turn_style},
        fusion={"scale_init": 0.5}, corpus=["walk to the sofa and stop."], text_layers=text_layers,
    ).eval()


def _run_agent(policy, frames, retention="full", **kwargs):
    agent = Agent(policy, retention, **kwargs)
    agent.reset("walk to the sofa and stop.")
    actions = [agent.act(np.ascontiguousarray(f))[0] for f in frames]
    return agent, actions, torch.stack([d.first_logits for d in agent.decisions])


def _windows(policy, rgb, actions, geometry, width=WINDOW):
    """Window examples of `width` turns over a trajectory with the agent's own actions as the turns' answers."""
    examples = []
    for s in range(0, len(rgb), width):
        memory = sample_history(s, MEMORY)
        frames = [*memory, *range(s, min(s + width, len(rgb)))]
        pixels = torch.cat([policy.processor.preprocess(np.ascontiguousarray(rgb[f]))[1] for f in frames])
        examples.append({"instruction": "walk to the sofa and stop.", "num_history": len(memory),
                         "turns": [[a] for a in actions[s : s + width]], "pixel_values": pixels,
                         "geometry": {d: geometry[d][frames] for d in geometry}})
    return examples


@pytest.mark.parametrize("text_layers,turn_style", [("hybrid", "chat"), ("full_attention", "chat"),
                                                    ("linear_first", "chat"), ("hybrid", "compact")])
def test_training_windows_give_the_agents_per_turn_logits_with_full_retention(data, text_layers, turn_style):
    policy = _policy(text_layers=text_layers, turn_style=turn_style)
    trajectories = Trajectories(data)
    rgb = trajectories.rgb(0, list(range(trajectories.entries[0].num_frames)))
    _, actions, logits = _run_agent(policy, rgb)
    # the training sample builder (GFM streamed with full retention) gives the same frames and features
    samples = StepSamples(trajectories, policy)
    assert [samples.index[i] for i in range(3)] == [(0, 0), (0, WINDOW), (0, 2 * WINDOW)]
    built = [samples.example(i, position=0) for i in range(3)]
    assert [len(ex["turns"]) for ex in built] == [4, 4, 3]
    assert [ex["num_history"] for ex in built] == [0, 2, 2]
    for ex, s in zip(built, (0, WINDOW, 2 * WINDOW), strict=True):
        ex["turns"] = [[a] for a in actions[s : s + WINDOW]]
        ex["instruction"] = "walk to the sofa and stop."
    scores = teacher_forced_scores(policy, built)
    assert scores.shape == logits.shape == (len(rgb), 4)
    assert torch.allclose(scores, logits, atol=1e-4), (scores - logits).abs().max()
    # a different action fed back at turn 1 changes the later turns of that window only
    changed = [dict(ex) for ex in built]
    changed[0]["turns"] = [changed[0]["turns"][0], [3 if actions[1] != 3 else 2], *changed[0]["turns"][2:]]
    other = teacher_forced_scores(policy, changed)
    assert torch.allclose(other[:2], scores[:2], atol=1e-6)
    assert not torch.allclose(other[2:4], scores[2:4], atol=1e-4)
    assert torch.allclose(other[4:], scores[4:], atol=1e-6)


def test_windows_without_memory_frames_give_the_agents_per_turn_logits(data):
    policy = _policy(memory=0)
    trajectories = Trajectories(data)
    rgb = trajectories.rgb(0, list(range(trajectories.entries[0].num_frames)))
    _, actions, logits = _run_agent(policy, rgb)
    built = [StepSamples(trajectories, policy).example(i, position=0) for i in range(3)]
    assert [ex["num_history"] for ex in built] == [0, 0, 0]  # every window re-prefills the instruction alone
    for ex, s in zip(built, (0, WINDOW, 2 * WINDOW), strict=True):
        ex["turns"] = [[a] for a in actions[s : s + WINDOW]]
        ex["instruction"] = "walk to the sofa and stop."
    scores = teacher_forced_scores(policy, built)
    assert torch.allclose(scores, logits, atol=1e-4), (scores - logits).abs().max()


@pytest.mark.parametrize("text_layers", ["hybrid", "full_attention", "alternating"])
def test_training_windows_give_the_agents_per_turn_logits_with_navigation_900k(tmp_path, text_layers):
    write_synthetic(tmp_path / "long", num_trajectories=1, frames=44, size=64)
    rgb = Trajectories(tmp_path / "long").rgb(0, list(range(44)))
    policy = _policy(seed=1, text_layers=text_layers)
    agent, actions, logits = _run_agent(policy, rgb, "navigation", retention_kwargs={"budgets": "900K"})
    full_agent, _, _ = _run_agent(policy, rgb)
    last = agent.features[-1][23]
    assert not torch.allclose(last, full_agent.features[-1][23], atol=1e-4)  # the budget evicted memory
    geometry = {d: torch.stack([f[d] for f in agent.features]) for d in agent.fusion_depths}
    scores = teacher_forced_scores(policy, _windows(policy, rgb, actions, geometry))
    assert torch.allclose(scores, logits, atol=1e-4), (scores - logits).abs().max()


@pytest.mark.parametrize("turn_style", ["chat", "compact"])
def test_dialogue_agent_reusing_its_cache_equals_re_encoding_each_window(data, turn_style):
    policy = _policy(seed=2, turn_style=turn_style)
    rgb = Trajectories(data).rgb(1, list(range(11)))
    cached, actions, logits = _run_agent(policy, rgb)
    _, again, recomputed = _run_agent(policy, rgb, reuse_history=False)
    assert actions == again
    assert torch.allclose(logits, recomputed, atol=1e-4)
    turns = [s.prompt_tokens for s in cached.stats]
    assert turns[1] > turns[0] and turns[WINDOW] < turns[WINDOW - 1]  # the window grows, then restarts
    assert [s.history_frames for s in cached.stats[: WINDOW + 1]] == [0, 0, 0, 0, 2]


def test_a_shorter_window_at_inference_restarts_every_few_turns_as_training_windows_of_that_length(data):
    policy = _policy(seed=3)
    policy.use_window_turns(2)
    rgb = Trajectories(data).rgb(0, list(range(11)))
    agent, actions, logits = _run_agent(policy, rgb)
    assert [s.history_frames for s in agent.stats[:5]] == [0, 0, 2, 2, 2]  # memory frames from step 2 on
    tokens = [s.prompt_tokens for s in agent.stats]
    # every window from step 2 on is re-prefilled alike: its first turn, then one turn more
    assert tokens[1] > tokens[0] and len(set(tokens[2::2])) == 1 and len(set(tokens[3::2])) == 1 and tokens[3] > tokens[2]
    geometry = {d: torch.stack([f[d] for f in agent.features]) for d in agent.fusion_depths}
    scores = teacher_forced_scores(policy, _windows(policy, rgb, actions, geometry, width=2))
    assert torch.allclose(scores, logits, atol=1e-4), (scores - logits).abs().max()


def test_compact_turns_drop_the_chat_headers_and_nothing_else():
    chat, compact = _policy().processor, _policy(turn_style="compact").processor
    instruction, turns = "walk to the sofa and stop.", [[1], [2], [0]]
    a, b = chat.encode_dialogue(instruction, MEMORY, turns), compact.encode_dialogue(instruction, MEMORY, turns)
    headers = len(chat.tokenizer.encode("\n<|im_start|>user\n")), len(chat.tokenizer.encode("<|im_end|>\n<|im_start|>assistant\n"))
    assert len(a.ids) - len(b.ids) == len(turns) * headers[1] + (len(turns) - 1) * headers[0]
    # the same prefix, images and answers, in the same order
    assert compact.window_prefix(instruction, MEMORY) == chat.window_prefix(instruction, MEMORY)
    image = chat.image_token_id
    assert [t for t in a.ids if t == image] == [t for t in b.ids if t == image]
    assert [t for t, o in zip(a.ids, a.owner, strict=True) if o >= 0] == [t for t, o in zip(b.ids, b.owner, strict=True) if o >= 0]
    assert compact.turn_query(first=False) == compact.turn_query(first=True)
    with pytest.raises(ValueError, match="turn_style"):
        AdaGeoVLNPolicy.from_preset("tiny", processor={"turn_style": "compact"}, corpus=["walk."])
    with pytest.raises(ValueError, match="turn_style"):
        AdaGeoVLNPolicy.from_preset("tiny", processor={"prompt_mode": "dialogue", "turn_style": "short"}, corpus=["walk."])


def test_window_turns_are_a_dialogue_setting():
    torch.manual_seed(0)
    per_step = AdaGeoVLNPolicy.from_preset("tiny", corpus=["walk to the sofa and stop."])
    with pytest.raises(ConfigError, match="prompt_mode 'per_step'"):
        per_step.use_window_turns(2)
    with pytest.raises(ConfigError, match="window_turns must be >= 1"):
        _policy().use_window_turns(0)


def test_a_one_turn_window_is_the_per_step_sample():
    policy = _policy()
    processor = policy.processor
    ids, owner, room_at = processor.encode_dialogue("walk to the sofa and stop.", 3, [[1]])
    prompt = processor.encode_prompt("walk to the sofa and stop.", 3)
    assert ids == prompt.input_ids.tolist() + processor.encode_actions([1])
    assert owner == [-1] * len(prompt) + [0] * len(processor.encode_actions([1]))
    assert room_at == []  # no room hints


def test_dialogue_sft_supervises_every_turn_and_weighs_each_by_its_action(data):
    config = sft_preset("tiny")
    config.data = str(data)
    config.processor = {"prompt_mode": "dialogue", "window_turns": WINDOW, "num_history": MEMORY}
    config.class_balance = 1.0
    task = SFTTask(config)
    assert task.num_samples() == 2 * 3  # two 11-frame trajectories, windows at 0, 4, 8
    turns = [task.samples.turns(i) for i in range(task.num_samples())]
    assert sum(len(t) for t in turns) == 22  # every frame's label is a turn
    labels = Trajectories(data).entries[0].step_labels()
    assert [t[0] for w in turns[:3] for t in w] == list(labels)
    weights = task.action_weights
    expected_units = sum(float(weights[t[0]]) * 2 for w in turns[:2] for t in w)  # action token + <|im_end|>
    assert task.units([0, 1], [0, 1]) == pytest.approx(expected_units)


def test_a_dagger_window_shows_the_executed_actions_and_supervises_the_teachers_labels(tmp_path):
    from dataclasses import replace

    from adageovln.data.annotations import read_annotations, write_annotations

    write_synthetic(tmp_path, num_trajectories=1, frames=6, size=64)
    entry = read_annotations(tmp_path)[0]
    labels = entry.step_labels()
    executed = [3 if a != 3 else 2 for a in labels[:2]] + list(labels[2:])  # the learner deviated at frames 0, 1
    write_annotations(tmp_path, [replace(entry, extra={**entry.extra, "executed_actions": executed})])
    config = sft_preset("tiny")
    config.data = str(tmp_path)
    config.processor = {"prompt_mode": "dialogue", "window_turns": WINDOW, "num_history": MEMORY}
    task = SFTTask(config)
    policy, processor = task.policy.eval(), task.policy.processor
    example = task.samples.example(0, position=0)
    assert example["turns"] == [[a] for a in labels[:WINDOW]]
    assert example["answers"] == [[a] for a in executed[:WINDOW]]
    batch = policy.make_batch([example])
    row, targets, weights = batch["input_ids"][0], batch["labels"][0], batch["label_weights"][0]
    # the sequence shows the executed answers; a deviating turn supervises only its first token
    shown = processor.encode_dialogue(example["instruction"], 0, example["answers"]).ids
    assert row[: len(shown)].tolist() == shown
    turn = batch["answer_turns"][0]
    for i in range(WINDOW):
        positions = torch.nonzero(turn == i).flatten()
        if i < 2:
            assert targets[positions[0]] == processor.action_pieces(0)[labels[i]][0]
            assert (targets[positions[1:]] == -100).all() and (weights[positions[1:]] == 0).all()
        else:
            assert torch.equal(targets[positions], row[positions])
    assert task.units([0], [0]) == pytest.approx(float(weights.sum()))
    # the turns' logits are those of the same sequence with the executed actions as targets (what the Agent saw)
    as_driven = {k: v for k, v in example.items() if k != "answers"}
    as_driven["turns"] = example["answers"]
    assert torch.allclose(teacher_forced_scores(policy, [example]), teacher_forced_scores(policy, [as_driven]), atol=1e-6)


def test_hidden_answers_give_the_agents_per_turn_logits_whatever_actions_were_taken(data):
    policy = _policy(seed=3, answer_history="hidden")
    trajectories = Trajectories(data)
    rgb = trajectories.rgb(0, list(range(trajectories.entries[0].num_frames)))
    _, actions, logits = _run_agent(policy, rgb)
    samples = StepSamples(trajectories, policy)
    built = [samples.example(i, position=0) for i in range(3)]
    for ex, s in zip(built, (0, WINDOW, 2 * WINDOW), strict=True):
        ex["turns"] = [[a] for a in actions[s : s + WINDOW]]
        ex["instruction"] = "walk to the sofa and stop."
    scores = teacher_forced_scores(policy, built)
    assert torch.allclose(scores, logits, atol=1e-4), (scores - logits).abs().max()
    # every turn's answer is <|im_end|> alone, supervised with the label's first token
    processor = policy.processor
    ids, owner, _ = processor.encode_dialogue("walk to the sofa and stop.", 0, [[1], [3], [0]])
    assert [ids[i] for i, o in enumerate(owner) if o >= 0] == [processor.im_end_id] * 3
    assert processor.answer_targets([3], [1]) == [processor.action_pieces(0)[3][0]]
    # so another action fed back changes no later turn (with the actions shown it does, see above)
    changed = [dict(ex) for ex in built]
    changed[0]["turns"] = [changed[0]["turns"][0], [3 if actions[1] != 3 else 2], *changed[0]["turns"][2:]]
    assert torch.allclose(teacher_forced_scores(policy, changed), scores, atol=1e-6)


def test_hidden_answers_need_dialogue_windows_of_one_action():
    from adageovln.policy.processor import ProcessorConfig

    with pytest.raises(ValueError, match="answer_history='hidden' needs prompt_mode='dialogue'"):
        ProcessorConfig(answer_history="hidden")
    with pytest.raises(ValueError, match="actions_per_call=1"):
        ProcessorConfig(prompt_mode="dialogue", actions_per_call=4, answer_history="hidden")
    with pytest.raises(ValueError, match="answer_history must be one of"):
        ProcessorConfig(prompt_mode="dialogue", answer_history="masked")


def test_sft_from_a_checkpoint_can_switch_its_answers_to_hidden(tmp_path, data):
    from adageovln.training.sft import build_policy

    source = _policy(seed=4)
    source.save_pretrained(tmp_path / "shown")
    config = sft_preset("tiny")
    config.init, config.init_processor = str(tmp_path / "shown"), {"answer_history": "hidden"}
    policy = build_policy(config, [])
    assert policy.processor.config.answer_history == "hidden"
    assert policy.processor.config.window_turns == WINDOW  # the checkpoint's other fields stay
    assert all(torch.equal(a, b) for a, b in zip(policy.state_dict().values(), source.state_dict().values()))
    policy.save_pretrained(tmp_path / "hidden")
    assert AdaGeoVLNPolicy.from_pretrained(tmp_path / "hidden").processor.config.answer_history == "hidden"


def test_held_out_validation_reports_how_often_labels_repeat_within_windows(data):
    from adageovln.training.sft import held_out_validator

    result = held_out_validator(data, max_samples=64)(_policy(seed=5))
    labels = [e.step_labels() for e in Trajectories(data).entries]
    repeats = [lab[t] == lab[t - 1] for lab in labels for t in range(len(lab)) if t % WINDOW]
    assert result["val_label_repeat_rate"] == pytest.approx(sum(repeats) / len(repeats))
    assert 0 <= result["val_repeat_rate"] <= 1
    # the false-STOP rate by window index: one per window holding a moving label (11 frames, windows of 4)
    by_window = {k: v for k, v in result.items() if k.startswith("val_false_stop_rate_window")}
    assert sorted(by_window) == [f"val_false_stop_rate_window{w}" for w in range(3)]
    assert all(0 <= v <= 1 for v in by_window.values())


def test_marked_accuracy_splits_the_marked_turns_by_their_label():
    from adageovln.training.sft import marked_accuracy

    # labels: STOP 0, MOVE_FORWARD 1, TURN_LEFT 2, TURN_RIGHT 3; the last two turns are not marked
    target = torch.tensor([1, 1, 2, 2, 3, 3, 1])
    predicted = torch.tensor([1, 2, 2, 2, 2, 3, 3])
    marked = torch.tensor([True, True, True, True, True, False, False])
    out = marked_accuracy(predicted, target, marked)
    assert out["val_marked_accuracy"] == pytest.approx(3 / 5) and out["val_marked_labels"] == 5
    assert out["val_marked_acc_MOVE_FORWARD"] == pytest.approx(0.5) and out["val_marked_labels_MOVE_FORWARD"] == 2
    assert out["val_marked_acc_TURN_LEFT"] == 1.0 and out["val_marked_labels_TURN_LEFT"] == 2
    assert out["val_marked_acc_TURN_RIGHT"] == 0.0 and out["val_marked_labels_TURN_RIGHT"] == 1
    assert "val_marked_acc_STOP" not in out  # no marked STOP label
    assert marked_accuracy(predicted, target, torch.zeros(7, dtype=torch.bool)) == {}


def test_held_out_validation_scores_the_marked_turns_of_a_marked_root(data, tmp_path):
    from adageovln.data.annotations import write_linked_root
    from adageovln.training.frame_weights import label_changes, mark_label_changes, scale_frames
    from adageovln.training.sft import held_out_validator

    policy = _policy(seed=5)
    plain = held_out_validator(data, max_samples=64)(policy)
    assert "val_marked_accuracy" not in plain  # nothing marked
    mark_label_changes([data], tmp_path / "m", weight=3.0, min_run=2)
    result = held_out_validator(tmp_path / "m" / data.name, max_samples=64)(policy)
    entries = Trajectories(data).entries
    assert result["val_marked_labels"] == sum(len(label_changes(e.step_labels(), min_run=2)) for e in entries) > 0
    assert 0 <= result["val_marked_accuracy"] <= 1
    only = held_out_validator(tmp_path / "m" / data.name, max_samples=64, weighted_only=True)(policy)
    assert only["val_marked_labels"] == result["val_marked_labels"]  # every marked turn, in fewer windows
    assert only["val_marked_accuracy"] == pytest.approx(result["val_marked_accuracy"])
    assert only["val_labels"] < result["val_labels"]  # the windows without a marked turn left out
    # every frame marked: the marked turns are all the turns
    write_linked_root(data, tmp_path / "all", [scale_frames(e, list(range(e.num_frames)), 2.0) for e in entries])
    everything = held_out_validator(tmp_path / "all", max_samples=64)(policy)
    assert everything["val_marked_labels"] == plain["val_labels"]
    assert everything["val_marked_accuracy"] == pytest.approx(plain["val_accuracy"])


def test_false_stops_by_window_count_only_that_windows_moving_labels():
    from adageovln.training.sft import false_stop_by_window

    stop, forward = 0, 1
    target = torch.tensor([forward, forward, forward, stop, forward, stop])
    predicted = torch.tensor([stop, forward, forward, stop, stop, forward])
    window = torch.tensor([0, 0, 1, 1, 2, 3])
    rates = false_stop_by_window(predicted, target, window)
    # window 3 holds only a STOP label: no rate
    assert rates == {"val_false_stop_rate_window0": 0.5, "val_false_stop_rate_window1": 0.0,
                     "val_false_stop_rate_window2": 1.0}


def _act_with_teacher_steps(agent, rgb, forced: dict[int, int]) -> list[int]:
    """Run `agent` over `rgb`, the actions of `forced` (step -> action) executed instead of its own."""
    agent.reset("walk to the sofa and stop.")
    return [agent.act(np.ascontiguousarray(f), executed=[forced[t]] if t in forced else None)[0]
            for t, f in enumerate(rgb)]


@pytest.mark.parametrize("reuse_history", [True, False])
def test_an_agent_told_what_ran_shows_it_to_later_turns_as_a_dagger_window_does(data, reuse_history):
    policy = _policy(seed=3)
    rgb = Trajectories(data).rgb(0, list(range(11)))
    _, own, own_logits = _run_agent(policy, rgb)
    # a teacher drove steps 1, 2, 5 and 8 with an action the agent would not have chosen
    forced = {t: next(a for a in (1, 2, 3) if a != own[t]) for t in (1, 2, 5, 8)}
    agent = Agent(policy, reuse_history=reuse_history)
    executed = _act_with_teacher_steps(agent, rgb, forced)
    assert [executed[t] for t in forced] == list(forced.values())
    assert len(agent.features) == len(rgb) and len(agent.decisions) == len(rgb) - len(forced)
    assert [s.actions[0] for s in agent.stats] == executed
    assert [agent.stats[t].vlm_forward_passes for t in forced] == [int(reuse_history)] * len(forced)
    decided = [t for t in range(len(rgb)) if t not in forced]
    logits = torch.stack([d.first_logits for d in agent.decisions])
    geometry = {d: torch.stack([f[d] for f in agent.features]) for d in agent.fusion_depths}
    scores = teacher_forced_scores(policy, _windows(policy, rgb, executed, geometry))
    assert torch.allclose(scores[decided], logits, atol=1e-4), (scores[decided] - logits).abs().max()
    # the shown answers matter: turn 3 follows two forced turns in its window
    assert not torch.allclose(logits[decided.index(3)], own_logits[3], atol=1e-4)
    assert torch.allclose(logits[0], own_logits[0], atol=1e-6)


def test_a_per_step_agent_told_what_ran_keeps_the_frame_and_decides_as_before(data):
    torch.manual_seed(4)
    policy = AdaGeoVLNPolicy.from_preset("tiny", corpus=["walk to the sofa and stop."]).eval()
    assert policy.processor.config.prompt_mode == "per_step"
    rgb = Trajectories(data).rgb(1, list(range(7)))
    _, _, own_logits = _run_agent(policy, rgb)
    agent = Agent(policy)
    executed = _act_with_teacher_steps(agent, rgb, {2: 3, 3: 3})
    assert executed[2:4] == [3, 3] and len(agent.features) == len(rgb)
    logits = torch.stack([d.first_logits for d in agent.decisions])
    assert torch.allclose(logits, own_logits[[0, 1, 4, 5, 6]], atol=1e-5)  # its prompt shows frames, not actions
    assert [s.vlm_forward_passes for s in agent.stats][2:4] == [0, 0]
    with pytest.raises(ValueError, match="executed must hold"):
        agent.act(np.ascontiguousarray(rgb[0]), executed=[1, 1])


def test_frame_weights_multiply_each_turns_weight_and_bad_ones_are_refused(tmp_path):
    from dataclasses import replace

    from adageovln.data.annotations import read_annotations, write_annotations
    from adageovln.errors import DatasetError

    write_synthetic(tmp_path, num_trajectories=1, frames=6, size=64)
    config = sft_preset("tiny")
    config.data = str(tmp_path)
    config.processor = {"prompt_mode": "dialogue", "window_turns": WINDOW, "num_history": MEMORY}
    plain = SFTTask(config).units([0, 1], [0, 1])
    entry = read_annotations(tmp_path)[0]
    weights = [1.0, 3.0, 1.0, 1.0, 0.0, 1.0][: entry.num_frames]
    write_annotations(tmp_path, [replace(entry, extra={**entry.extra, "frame_weights": weights})])
    task = SFTTask(config)
    assert task.samples.turn_frame_weights(0) == weights[:WINDOW]
    tokens_per_turn = plain / entry.num_frames  # no class balance: every turn's tokens count 1
    assert task.units([0, 1], [0, 1]) == pytest.approx(tokens_per_turn * sum(weights))
    parting = [1.0, 3.0, 1.0, 1.0, 1.0, 1.0][: entry.num_frames]  # only the first window holds a weight
    write_annotations(tmp_path, [replace(entry, extra={**entry.extra, "frame_weights": parting})])
    config.weighted_windows_only = True
    kept = SFTTask(config).samples
    assert len(task.samples) == 2 and len(kept) == 1 and kept.turn_frame_weights(0) == parting[:WINDOW]
    write_annotations(tmp_path, [entry])  # no frame_weights: every window stays
    assert len(SFTTask(config).samples) == 2
    config.weighted_windows_only = False
    write_annotations(tmp_path, [replace(entry, extra={**entry.extra, "frame_weights": [1.0, -1.0]})])
    with pytest.raises(DatasetError, match="frame_weights must hold one number >= 0 per frame"):
        SFTTask(config)


ROOMS = ["bedroom", "kitchen", "hallway"]


def _room_policy(seed=0):
    torch.manual_seed(seed)
    return AdaGeoVLNPolicy.from_preset(
        "tiny", processor={"prompt_mode": "dialogue", "window_turns": WINDOW, "num_history": MEMORY,
                           "room_template": " You are in the {room}.", "room_names": ROOMS},
        fusion={"scale_init": 0.5}, corpus=["walk out of the bedroom into the hallway and stop in the kitchen."],
    ).eval()


def test_room_hints_name_each_turns_room_after_its_image_and_supervise_its_first_token():
    policy = _room_policy()
    processor = policy.processor
    ids, owner, room_at = processor.encode_dialogue("walk to the sofa and stop.", 1, [[1], [2], [0]], rooms=[2, 0, 1])
    assert [ids[a] for a in room_at] == [processor.room_pieces[r][0] for r in (2, 0, 1)]
    assert all(owner[a] == -1 for a in room_at)  # a room name is part of the query, not of an answer
    assert processor.turn_query(False, 1) == processor.turn_query_parts(False)[0] + list(processor.room_pieces[1]) + \
        processor.turn_query_parts(False)[1]
    frame, pixels = processor.preprocess(np.zeros((64, 64, 3), np.uint8))
    example = {"instruction": "walk to the sofa and stop.", "num_history": 1, "turns": [[1], [2], [0]], "rooms": [2, 0, 1],
               "pixel_values": torch.cat([pixels] * 4), "geometry": policy.geometry_features(torch.stack([frame] * 4))}
    batch = policy.make_batch([example], room_weight=0.5)
    labels, weights = batch["labels"][0], batch["label_weights"][0]
    assert [int(labels[a]) for a in room_at] == [processor.room_pieces[r][0] for r in (2, 0, 1)]
    assert [float(weights[a]) for a in room_at] == [0.5] * 3
    assert int((batch["answer_turns"][0] >= 0).sum()) == sum(len(processor.encode_actions([a])) for a in (1, 2, 0))
    unsupervised = policy.make_batch([{**example, "room_weight": 0.0}])
    assert all(int(unsupervised["labels"][0, a]) == -100 for a in room_at)
    assert torch.equal(unsupervised["input_ids"], batch["input_ids"])  # shown all the same
    with pytest.raises(ValueError, match="one room per turn"):
        processor.encode_dialogue("walk to the sofa and stop.", 1, [[1], [2]], rooms=[0])
    with pytest.raises(ValueError, match="a class 0..2"):
        processor.turn_query(True, 3)
    with pytest.raises(ValueError, match="needs prompt_mode='dialogue'"):
        type(processor.config)(room_template=" You are in the {room}.", room_names=ROOMS)


@pytest.mark.parametrize("reuse_history", [True, False])
def test_training_windows_with_room_hints_give_the_agents_logits_whether_it_names_the_rooms_or_is_told(data, reuse_history):
    policy = _room_policy(seed=2)
    trajectories = Trajectories(data)
    rgb = trajectories.rgb(0, list(range(trajectories.entries[0].num_frames)))
    # the agent reads each room from its own logits; the training path, fed those rooms, gives the same logits
    agent, actions, logits = _run_agent(policy, rgb, reuse_history=reuse_history)
    rooms = agent.rooms
    assert len(rooms) == len(rgb) and all(0 <= r < len(ROOMS) for r in rooms)
    geometry = {d: torch.stack([f[d] for f in agent.features]) for d in agent.fusion_depths}
    examples = _windows(policy, rgb, actions, geometry)
    for ex, s in zip(examples, range(0, len(rgb), WINDOW), strict=True):
        ex["rooms"] = rooms[s : s + WINDOW]
    assert torch.allclose(teacher_forced_scores(policy, examples), logits, atol=1e-4)
    # told other rooms (an oracle), it shows them and decides otherwise
    told = [(r + 1) % len(ROOMS) for r in rooms]
    oracle = Agent(policy, "full", reuse_history=reuse_history)
    oracle.reset("walk to the sofa and stop.")
    forced = [oracle.act(np.ascontiguousarray(f), room=r)[0] for f, r in zip(rgb, told, strict=True)]
    assert oracle.rooms == told
    for ex, s in zip(examples, range(0, len(rgb), WINDOW), strict=True):
        ex["rooms"], ex["turns"] = told[s : s + WINDOW], [[a] for a in forced[s : s + WINDOW]]
    oracle_logits = torch.stack([d.first_logits for d in oracle.decisions])
    assert torch.allclose(teacher_forced_scores(policy, examples), oracle_logits, atol=1e-4)
    assert not torch.allclose(oracle_logits, logits, atol=1e-4)
    plain = Agent(_policy(), "full")
    plain.reset("walk to the sofa and stop.")
    with pytest.raises(ValueError, match="writes no room hints"):
        plain.act(np.ascontiguousarray(rgb[0]), room=0)


def test_the_agents_sub_goal_probabilities_are_the_training_paths_head_at_each_turns_decision(data):
    from adageovln.training.sft import LogitsCapture

    policy = _policy()
    torch.manual_seed(1)
    policy.add_subgoal_head(2, "goal_view")
    policy.eval()
    trajectories = Trajectories(data)
    rgb = trajectories.rgb(0, list(range(trajectories.entries[0].num_frames)))
    agent, actions, _ = _run_agent(policy, rgb)
    probs = torch.stack([d.subgoal_probs for d in agent.decisions])
    assert probs.shape == (len(rgb), 2) and torch.allclose(probs.sum(1), torch.ones(len(rgb)))
    assert float(probs[:, 1].max() - probs[:, 1].min()) > 1e-4  # the head reads each turn's own state
    samples = StepSamples(trajectories, policy)
    built = [samples.example(i, position=0) for i in range(3)]
    for ex, s in zip(built, (0, WINDOW, 2 * WINDOW), strict=True):
        ex["turns"] = [[a] for a in actions[s : s + WINDOW]]
        ex["instruction"] = "walk to the sofa and stop."
        ex["subgoals"] = [0] * len(ex["turns"])
    capture = LogitsCapture(policy.subgoal_head)
    try:
        with torch.no_grad():
            policy({**policy.make_batch(built), "subgoal_weight": 1.0})
    finally:
        capture.close()
    assert torch.allclose(torch.softmax(capture.logits.float(), dim=1), probs, atol=1e-4)
    plain, _, _ = _run_agent(_policy(), rgb[:2])
    assert all(d.subgoal_probs is None for d in plain.decisions)  # no head, nothing read
