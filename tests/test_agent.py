"""The streaming Agent on the tiny preset: every retention policy, determinism, save/load, reuse."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch

from adageovln.memory import RETENTION_POLICIES
from adageovln.policy import AdaGeoVLNPolicy, Agent

INSTRUCTION = "Walk past the table, turn left at the door and stop in front of the sofa."
STEPS = 30
BUDGET = 24 * 21 * 6  # tiny GFM: 24 global layers × 21 tokens per frame × 6 frames


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0})


def _observations(n=STEPS, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8) for _ in range(n)]


def _retention_kwargs(name):
    params = inspect.signature(RETENTION_POLICIES[name]).parameters
    kwargs = {}
    if "budgets" in params:
        kwargs["budgets"] = BUDGET
    if "start_frames" in params:
        kwargs.update(start_frames=2, recent_frames=4)
    return kwargs


def _episode(agent, observations=None):
    agent.reset(INSTRUCTION, {"episode_id": "0"})
    actions = [agent.act(rgb) for rgb in (observations or _observations())]
    logits = torch.stack([d.first_logits for d in agent.decisions])
    return actions, logits


@pytest.mark.parametrize("retention", sorted(RETENTION_POLICIES))
def test_tiny_agent_runs_an_episode_with_every_retention_policy(policy, retention):
    agent = Agent(policy, retention, _retention_kwargs(retention))
    actions, _ = _episode(agent)
    assert len(actions) == STEPS and all(len(a) == 1 and a[0] in (0, 1, 2, 3) for a in actions)
    stats = agent.stats
    assert [s.step for s in stats] == list(range(STEPS))
    assert [s.history_frames for s in stats] == [min(t, 8) for t in range(STEPS)]
    tokens = policy.processor.config.tokens_per_image
    assert all(s.prompt_tokens > (s.history_frames + 1) * tokens for s in stats)
    assert all(s.latency_gfm_s > 0 and s.latency_vlm_s > 0 and s.latency_retention_s >= 0 for s in stats)
    assert stats[-1].kv_bytes == agent.stream.memory.nbytes > 0
    full_bytes = 2 * 24 * STEPS * 21 * policy.gfm.config.embed_dim * 4  # K+V, 24 layers, fp32
    if retention == "full":
        assert stats[-1].kv_bytes == full_bytes
    else:
        assert stats[-1].kv_bytes <= full_bytes
    if "budgets" in _retention_kwargs(retention) or retention == "start_recent":
        assert stats[-1].kv_bytes < full_bytes


def test_the_agent_is_deterministic_and_episodes_are_independent(policy):
    torch.manual_seed(0)
    twin = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0})
    first = _episode(Agent(policy, "navigation", {"budgets": BUDGET}))
    second = _episode(Agent(twin, "navigation", {"budgets": BUDGET}))
    assert first[0] == second[0] and torch.equal(first[1], second[1])
    agent = Agent(policy, "navigation", {"budgets": BUDGET})
    _episode(agent, _observations(seed=5))  # a different episode first
    again = _episode(agent)
    assert torch.equal(again[1], first[1])


def test_save_then_load_reproduces_identical_actions(policy, tmp_path):
    before = _episode(Agent(policy, "start_recent", _retention_kwargs("start_recent")))
    policy.save_pretrained(tmp_path / "tiny")
    loaded = AdaGeoVLNPolicy.from_pretrained(tmp_path / "tiny")
    after = _episode(Agent(loaded, "start_recent", _retention_kwargs("start_recent")))
    assert before[0] == after[0] and torch.equal(before[1], after[1])


def test_reusing_history_equals_re_encoding_it(policy):
    reuse = _episode(Agent(policy, "full", reuse_history=True))
    encode = _episode(Agent(policy, "full", reuse_history=False))
    assert reuse[0] == encode[0]
    assert torch.allclose(reuse[1], encode[1], atol=1e-4)


def test_segment_embeddings_are_unit_rows(policy):
    from adageovln.memory.segmentation import split_instruction

    agent = Agent(policy)
    e = agent.segment_embeddings(INSTRUCTION)
    assert e.shape == (len(split_instruction(INSTRUCTION)), 64)
    assert torch.allclose(e.norm(dim=1), torch.ones(e.shape[0]), atol=1e-5)


def test_agent_input_errors(policy):
    agent = Agent(policy)
    with pytest.raises(RuntimeError, match="reset"):
        agent.act(_observations(1)[0])
    agent.reset(INSTRUCTION)
    with pytest.raises(ValueError, match="uint8"):
        agent.act(np.zeros((60, 80, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="non-empty"):
        agent.reset("  ")
    with pytest.raises(ValueError, match="needs a GFM for a policy whose fusion reads depths"):
        Agent(AdaGeoVLNPolicy.from_preset("tiny", build_gfm=False))


def test_agents_sharing_one_policy_in_parallel_threads_equal_each_alone(policy):
    """Fusion injection is per thread: two sessions stepping concurrently on one policy get
    exactly the logits each gets alone (what the server's several workers rely on)."""
    import threading

    episodes = [("Go through the kitchen and stop at the red sofa.", _observations(12, seed=1)),
                ("Turn left, walk down the hallway and wait by the plant.", _observations(12, seed=2))]

    def run(instruction, observations, out, index, barrier=None):
        agent = Agent(policy, "full")
        agent.reset(instruction)
        for rgb in observations:
            if barrier is not None:
                barrier.wait()
            agent.act(rgb)
        out[index] = torch.stack([d.first_logits for d in agent.decisions])

    alone = [None, None]
    for i, (instruction, observations) in enumerate(episodes):
        run(instruction, observations, alone, i)
    together = [None, None]
    barrier = threading.Barrier(2)
    threads = [threading.Thread(target=run, args=(ins, obs, together, i, barrier)) for i, (ins, obs) in enumerate(episodes)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not torch.equal(alone[0], alone[1])
    for i in range(2):
        torch.testing.assert_close(together[i], alone[i], atol=1e-6, rtol=0)


def test_a_policy_without_fusion_never_runs_its_gfm():
    torch.manual_seed(0)
    plain = AdaGeoVLNPolicy.from_preset("tiny", "none")
    calls = []
    for module in plain.gfm.modules():  # any GFM computation at all would call one of these
        module.register_forward_pre_hook(lambda *a: calls.append(1))
    agent = Agent(plain, "start_recent", {"start_frames": 2, "recent_frames": 4})
    actions, _ = _episode(agent, _observations(6))
    assert not calls
    assert all(s.kv_bytes == 0 and s.latency_gfm_s == 0 and s.latency_retention_s == 0 for s in agent.stats)
    assert all(s.latency_vlm_s > 0 for s in agent.stats) and len(actions) == 6


def test_a_policy_without_fusion_needs_no_gfm():
    torch.manual_seed(0)
    with_gfm = AdaGeoVLNPolicy.from_preset("tiny", "none")
    without = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    without.load_state_dict(with_gfm.state_dict())
    observations = _observations(5)
    results = []
    for policy in (with_gfm, without):
        agent = Agent(policy, "start_recent", {"start_frames": 2, "recent_frames": 4})
        actions, _ = _episode(agent, observations)
        results.append((actions, torch.stack([d.first_logits for d in agent.decisions])))
    assert Agent(without).memory is None
    assert results[0][0] == results[1][0]
    torch.testing.assert_close(results[0][1], results[1][1], atol=0, rtol=0)


def test_a_policy_without_fusion_runs_under_any_retention_name_with_the_same_actions():
    """Nothing is retained without a GFM stream, so navigation retention (which needs Φ_11)
    neither fails nor changes the answer."""
    torch.manual_seed(0)
    plain = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    observations = _observations(5)
    runs = []
    for name, kwargs in (("navigation", None), ("start_recent", {"start_frames": 2, "recent_frames": 4})):
        agent = Agent(plain, name, kwargs)
        assert agent.retention is None and agent.memory is None
        actions, _ = _episode(agent, observations)
        runs.append((actions, torch.stack([d.first_logits for d in agent.decisions])))
    assert runs[0][0] == runs[1][0]
    torch.testing.assert_close(runs[0][1], runs[1][1], atol=0, rtol=0)


def test_stop_threshold_answers_stop_exactly_when_its_probability_reaches_it():
    import dataclasses

    torch.manual_seed(0)
    plain = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    # scores with P(STOP) = 0.1, 0.3, 0.5, 0.2 (the tiny tokenizer gives each action its own first token)
    p_stop = [0.1, 0.3, 0.5, 0.2]
    scripted = iter(torch.tensor([p, 1.0 - p - 0.2, 0.1, 0.1]).log() for p in p_stop)
    decide = plain.decide
    allowed = []

    def forward_with_scripted_scores(*args, **kwargs):
        allowed.append(0 not in kwargs["ruled_out"])
        return dataclasses.replace(decide(*args, **kwargs), actions=[1], first_logits=next(scripted))

    plain.decide = forward_with_scripted_scores
    ruled = Agent(plain, "full", stop_threshold=0.3)
    actions, _ = _episode(ruled, _observations(4))
    assert actions == [[1], [0], [0], [1]]  # STOP where P(STOP) >= 0.3, the best other action elsewhere
    assert allowed == [False] * 4  # the rule alone answers STOP
    assert [s.actions for s in ruled.stats] == actions
    with pytest.raises(ValueError, match="stop_threshold"):
        Agent(plain, "full", stop_threshold=0.0)
    with pytest.raises(ValueError, match="decoding='scores'"):
        Agent(plain, "full", stop_threshold=0.3, decoding="generate")


def test_decide_without_stop_answers_the_best_other_action():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    stop_token = policy.processor.action_pieces(0)[0][0]
    bias = torch.zeros(policy.vlm.get_output_embeddings().out_features)

    def shifted(module, inputs, output):
        return output + bias.to(output.dtype)

    policy.vlm.get_output_embeddings().register_forward_hook(shifted)
    prompt = policy.processor.encode_prompt("walk to the sofa", 0)
    _, pixels = policy.processor.preprocess(_observations(1)[0])
    images = policy.encode_images(pixels, 1)
    answers = {}
    for shift in (100.0, -100.0):  # STOP's first token far above, then far below the others
        bias[stop_token] = shift
        answers[shift] = (policy.decide(prompt, images, {}), policy.decide(prompt, images, {}, ruled_out=(0,)))
    assert answers[100.0][0].actions == [0]
    assert answers[100.0][1].actions == answers[-100.0][0].actions == answers[-100.0][1].actions
    assert answers[100.0][1].actions[0] != 0
    assert float(answers[100.0][1].first_logits[0]) > float(answers[100.0][1].first_logits[1:].max())  # STOP still scored
    with pytest.raises(ValueError, match="decoding='scores'"):
        policy.decide(prompt, images, {}, decoding="generate", ruled_out=(0,))


def _forward_then_left_policy():
    """The tiny policy with MOVE_FORWARD's first token far above the others (it always walks on),
    TURN_LEFT's second."""
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    bias = torch.zeros(policy.vlm.get_output_embeddings().out_features)
    bias[policy.processor.action_pieces(0)[1][0]] = 100.0
    bias[policy.processor.action_pieces(0)[2][0]] = 50.0
    policy.vlm.get_output_embeddings().register_forward_hook(lambda module, inputs, output: output + bias.to(output.dtype))
    return policy


def test_turn_when_blocked_rules_forward_out_after_a_bump_only():
    policy = _forward_then_left_policy()
    a, b, c = _observations(3)
    # a forward that moved (a -> b), one that did not (b -> b), then a turn that left the view (b -> b)
    frames = [a, b, b, b, c]
    plain = Agent(policy, "full")
    assert [x[0] for x in _episode(plain, frames)[0]] == [1, 1, 1, 1, 1]  # the same view, the same answer
    ruled = Agent(policy, "full", turn_when_blocked=True)
    actions = [x[0] for x in _episode(ruled, frames)[0]]
    assert actions == [1, 1, 2, 1, 1]  # the bump at call 2 turns; after a turn the same view is no bump
    assert ruled.blocked_calls == 1
    with pytest.raises(ValueError, match="turn_when_blocked needs decoding"):
        Agent(policy, "full", turn_when_blocked=True, decoding="generate")


def test_stop_after_forward_rules_stop_out_until_enough_forward_moves():
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", "none", build_gfm=False)
    bias = torch.zeros(policy.vlm.get_output_embeddings().out_features)
    stop, forward = (policy.processor.action_pieces(0)[a][0] for a in (0, 1))
    bias[stop], bias[forward] = 100.0, 50.0  # STOP first, MOVE_FORWARD when STOP is ruled out
    policy.vlm.get_output_embeddings().register_forward_hook(lambda module, inputs, output: output + bias.to(output.dtype))
    actions, _ = _episode(Agent(policy, "full", stop_after_forward=3), _observations(5))
    assert [x[0] for x in actions] == [1, 1, 1, 0, 0]
    assert [x[0] for x in _episode(Agent(policy, "full"), _observations(2))[0]] == [0, 0]
    with pytest.raises(ValueError, match="stop_after_forward must be"):
        Agent(policy, "full", stop_after_forward=-1)


@pytest.mark.parametrize("prompt_mode", ["per_step", "dialogue"])
def test_phi11_runs_once_per_step_and_gives_todays_results(prompt_mode):
    """The fusion Δ of a frame reuses the Φ₁₁ output that navigation retention computed for it:
    one Φ₁₁ call per step instead of two, with bit-identical Δ, retained memory and logits."""
    torch.manual_seed(0)
    policy = AdaGeoVLNPolicy.from_preset("tiny", fusion={"scale_init": 1.0}, processor={"prompt_mode": prompt_mode})
    gh, gw = policy.processor.config.vlm_grid
    site = policy.fusion.relevance_encoder(gh, gw).site
    calls = []
    hook = policy.fusion.branches[site].adapter.register_forward_hook(lambda *_: calls.append(1))
    try:
        shared = Agent(policy, "navigation", {"budgets": BUDGET})
        # today's path: a relevance encoder of its own, so the fusion computes Φ₁₁ again
        separate = Agent(policy, "navigation", {"budgets": BUDGET, "relevance_encoder": policy.fusion.relevance_encoder(gh, gw)})
        steps = 12
        runs = {}
        for name, agent in (("shared", shared), ("separate", separate)):
            calls.clear()
            runs[name] = _episode(agent, _observations(steps))
            runs[name] += (len(calls),)
    finally:
        hook.remove()
    assert runs["shared"][2] == steps and runs["separate"][2] == 2 * steps
    assert runs["shared"][0] == runs["separate"][0] and torch.equal(runs["shared"][1], runs["separate"][1])
    for a, b in zip(shared._delta_cache, separate._delta_cache, strict=True):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for a, b in zip(shared.memory.layers, separate.memory.layers, strict=True):
        assert torch.equal(a.ids, b.ids) and torch.equal(a.keys, b.keys)


def test_fusion_projection_of_the_wrong_shape_is_refused(policy):
    gh, gw = policy.processor.config.vlm_grid
    encoder = policy.fusion.relevance_encoder(gh, gw)
    features = {d: torch.randn(1, gh * gw, policy.fusion.config.feature_dim) for d in policy.fusion.config.depths}
    with pytest.raises(ValueError, match="projection"):
        policy.fusion_deltas(features, {encoder.site: torch.zeros(1, 3, 5)})
    with pytest.raises(KeyError, match="projections for"):
        policy.fusion_deltas(features, {"g99_l0": torch.zeros(1, 3, 5)})
