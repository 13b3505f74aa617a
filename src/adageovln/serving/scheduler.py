"""Fair inference scheduling: a queue per session, served round-robin by worker threads.

The model runs on worker threads, off the event loop (so sockets, health checks and decoding go
on while a step computes). Jobs wait in one FIFO queue per session. A free worker takes one job
from the session at the head of a rotation; that session rejoins the back of the rotation when
its job is done (if more are queued), so a client that pipelines requests cannot starve the
others (with n busy sessions and one worker each waits at most n-1 other steps), and one session
never runs two jobs at once (its Agent is sequential state). Steps of different sessions are not
batched (each Agent streams its own memory). `workers > 1` runs different sessions in parallel,
for a model that is safe to call from several threads at once (the server uses one worker: see
PolicyServer). The time a job waited is reported as its queueing time.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any


@dataclass
class JobResult:
    """`value` returned by the job; `queue_s` waited before it started; `run_s` it ran."""

    value: Any
    queue_s: float
    run_s: float


class FairScheduler:
    """`workers` threads; `initializer()` runs first on each (e.g. `torch.set_num_threads`, which
    is per thread for OpenMP)."""

    def __init__(
        self, workers: int = 1, initializer: Callable[[], None] | None = None, name: str = "adageovln-inference"
    ) -> None:
        if workers < 1:
            raise ValueError(f"FairScheduler needs at least one worker, got {workers}")
        self._initializer = initializer
        self._queues: dict[str, deque[tuple[Callable[[], Any], Future, float]]] = {}
        self._rotation: deque[str] = deque()  # sessions with queued jobs and none running
        self._running: set[str] = set()
        self._cond = threading.Condition()
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{i}", daemon=True) for i in range(workers)]
        for thread in self._threads:
            thread.start()

    def submit(self, session_id: str, job: Callable[[], Any]) -> Future:
        """Queue `job()` for `session_id`; the Future resolves to a `JobResult` (or the job's exception)."""
        future: Future = Future()
        with self._cond:
            if self._closed:
                raise RuntimeError("the scheduler is closed")
            queue = self._queues.setdefault(session_id, deque())
            queue.append((job, future, time.perf_counter()))
            if session_id not in self._running and session_id not in self._rotation:
                self._rotation.append(session_id)
            self._cond.notify()
        return future

    def drop(self, session_id: str) -> int:
        """Cancel the session's jobs that have not started; returns how many."""
        with self._cond:
            queue = self._queues.pop(session_id, deque())
            if session_id in self._rotation:
                self._rotation.remove(session_id)
        for _, future, _ in queue:
            future.cancel()
        return len(queue)

    @property
    def pending(self) -> int:
        """Jobs queued and not started, over all sessions."""
        with self._cond:
            return sum(len(q) for q in self._queues.values())

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        for thread in self._threads:
            thread.join()

    def _next(self):
        with self._cond:
            while not self._rotation and not self._closed:
                self._cond.wait()
            if not self._rotation:
                return None
            session_id = self._rotation.popleft()
            queue = self._queues[session_id]
            item = queue.popleft()
            if not queue:
                del self._queues[session_id]
            self._running.add(session_id)
            return session_id, item

    def _done(self, session_id: str) -> None:
        with self._cond:
            self._running.discard(session_id)
            if session_id in self._queues:
                self._rotation.append(session_id)
                self._cond.notify()

    def _work(self) -> None:
        if self._initializer is not None:
            self._initializer()
        while (next_job := self._next()) is not None:
            session_id, (job, future, queued) = next_job
            try:
                if future.set_running_or_notify_cancel():
                    start = time.perf_counter()
                    try:
                        value = job()
                    except BaseException as exc:  # delivered to the waiting session, the worker goes on
                        future.set_exception(exc)
                    else:
                        future.set_result(JobResult(value, start - queued, time.perf_counter() - start))
            finally:
                self._done(session_id)
