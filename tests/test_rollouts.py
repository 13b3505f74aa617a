"""The one episode loop (`evaluation.rollouts.rollout`) on a stand-in env: what it calls in which
order, its action cap, and k-action policies through `chunked`."""

from __future__ import annotations

import pytest

from adageovln.constants import MOVE_FORWARD, STOP, TURN_LEFT
from adageovln.evaluation.rollouts import chunked, rollout, run_episodes


class Corridor:
    """A NavEnv stand-in: observations are step counts; done on STOP or after `limit` actions."""

    def __init__(self, limit: int = 4) -> None:
        self.limit = limit
        self.calls: list[str] = []

    def reset(self, episode):
        self.calls.append(f"reset {episode.episode_id}")
        self.steps = 0
        return 0

    def step(self, action: int):
        self.calls.append(f"step {action}")
        self.steps += 1
        done = action == STOP or self.steps >= self.limit
        return self.steps, done, {"metrics": {"steps": float(self.steps)}} if done else {"moved": action}


class Episode:
    episode_id = "e1"


def test_the_loop_resets_builds_the_actor_observes_and_steps_until_done():
    env, seen, infos = Corridor(), [], []

    def actor(env_, episode):
        env.calls.append("actor")
        return lambda obs, info: infos.append(info) or (STOP if obs == 2 else MOVE_FORWARD)

    done = rollout(env, Episode(), actor, observe=lambda obs, finished: seen.append((obs, finished)))
    assert env.calls == ["reset e1", "actor", "step 1", "step 1", "step 0"]
    assert seen == [(0, False), (1, False), (2, False), (3, True)]
    assert infos == [{}, {"moved": 1}, {"moved": 1}]  # each act sees the info of the step before it
    assert done.actions == [MOVE_FORWARD, MOVE_FORWARD, STOP] and done.done and done.metrics == {"steps": 3.0}
    assert len(done.env_seconds) == 3 and done.seconds >= sum(done.env_seconds)


def test_max_actions_cuts_an_episode_the_env_did_not_end():
    done = rollout(Corridor(limit=10), Episode(), lambda env, ep: lambda obs, info: TURN_LEFT, max_actions=3)
    assert done.actions == [TURN_LEFT] * 3 and not done.done and done.metrics is None


def test_chunked_executes_each_answer_in_order_and_refuses_an_empty_one():
    answers = iter([[MOVE_FORWARD, TURN_LEFT], [STOP]])
    act = chunked(lambda obs: next(answers))
    assert [act(None, {}) for _ in range(3)] == [MOVE_FORWARD, TURN_LEFT, STOP]
    with pytest.raises(RuntimeError, match="the policy answered no action"):
        chunked(lambda obs: [])(None, {})


def test_run_episodes_records_the_final_metrics_with_the_episode_id():
    (record,) = run_episodes(Corridor(limit=2), [Episode()], lambda env, ep: lambda obs, info: MOVE_FORWARD)
    assert record["episode_id"] == "e1" and record["steps"] == 2.0 and record["seconds"] >= 0
