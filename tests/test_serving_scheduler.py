"""FairScheduler: round-robin over sessions, one job per session at a time, errors and cancellation."""

from __future__ import annotations

import threading
import time

import pytest

from adageovln.serving.scheduler import FairScheduler, JobResult


@pytest.fixture
def scheduler():
    s = FairScheduler(workers=1)
    yield s
    s.close()


def test_sessions_are_served_round_robin_and_queueing_time_is_reported(scheduler):
    gate = threading.Event()
    order: list[str] = []
    started = threading.Event()
    blocker = scheduler.submit("g", lambda: (started.set(), gate.wait(10))[1])
    assert started.wait(10)
    futures = [scheduler.submit(s, lambda s=s, i=i: order.append(f"{s}{i}")) for s, i in
               [("A", 1), ("A", 2), ("A", 3), ("B", 1), ("B", 2)]]
    assert scheduler.pending == 5
    time.sleep(0.05)
    gate.set()
    results = [f.result(10) for f in futures]
    assert blocker.result(10).value is True
    assert order == ["A1", "B1", "A2", "B2", "A3"]
    assert all(isinstance(r, JobResult) and r.queue_s >= 0.05 and r.run_s >= 0 for r in results)
    assert scheduler.pending == 0


def test_a_session_never_runs_two_jobs_at_once_while_sessions_run_in_parallel():
    scheduler = FairScheduler(workers=3)
    barrier = threading.Barrier(3, timeout=10)
    active: dict[str, int] = {}
    most: dict[str, int] = {}
    lock = threading.Lock()

    def job(session):
        with lock:
            active[session] = active.get(session, 0) + 1
            most[session] = max(most.get(session, 0), active[session])
        time.sleep(0.01)
        with lock:
            active[session] -= 1

    try:
        # three sessions meet at a barrier: only possible if three workers run them together
        meet = [scheduler.submit(s, barrier.wait) for s in "ABC"]
        assert sorted(f.result(10).value for f in meet) == [0, 1, 2]
        futures = [scheduler.submit("A", lambda: job("A")) for _ in range(6)]
        futures += [scheduler.submit("B", lambda: job("B")) for _ in range(3)]
        for f in futures:
            f.result(10)
        assert most == {"A": 1, "B": 1}
    finally:
        scheduler.close()


def test_a_failing_job_reaches_its_caller_and_the_worker_goes_on(scheduler):
    failed = scheduler.submit("A", lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        failed.result(10)
    assert scheduler.submit("A", lambda: 42).result(10).value == 42


def test_dropping_a_session_cancels_its_queued_jobs(scheduler):
    gate = threading.Event()
    started = threading.Event()
    running = scheduler.submit("A", lambda: (started.set(), gate.wait(10))[1])
    assert started.wait(10)
    queued = [scheduler.submit("A", lambda: "never") for _ in range(3)]
    other = scheduler.submit("B", lambda: "served")
    assert scheduler.drop("A") == 3
    gate.set()
    assert running.result(10).value is True and other.result(10).value == "served"
    assert all(f.cancelled() for f in queued) and scheduler.pending == 0


def test_a_closed_scheduler_refuses_jobs():
    scheduler = FairScheduler()
    scheduler.close()
    with pytest.raises(RuntimeError, match="closed"):
        scheduler.submit("A", lambda: None)
    with pytest.raises(ValueError, match="at least one worker"):
        FairScheduler(workers=0)
