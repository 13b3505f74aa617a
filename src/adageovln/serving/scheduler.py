"""Fair inference scheduling: one worker thread, round-robin over sessions.

The model runs on a single worker thread, off the event loop (so sockets, health checks and
decoding go on while a step computes). Jobs wait in one FIFO queue per session; the worker
takes one job from the session at the head of a rotation and moves that session to the back, so
a client that pipelines many requests cannot starve the others: with n busy sessions each waits
at most n-1 other steps. Steps of different sessions are not batched (each Agent streams its own
memory); the time a job waited is reported as its queueing time.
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
    """`initializer()` runs first on the worker thread (e.g. `torch.set_num_threads`, which is
    per thread for OpenMP)."""

    def __init__(self, name: str = "adageovln-inference", initializer: Callable[[], None] | None = None) -> None:
        self._initializer = initializer
        self._queues: dict[str, deque[tuple[Callable[[], Any], Future, float]]] = {}
        self._rotation: deque[str] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def submit(self, session_id: str, job: Callable[[], Any]) -> Future:
        """Queue `job()` for `session_id`; the Future resolves to a `JobResult` (or the job's exception)."""
        future: Future = Future()
        with self._cond:
            if self._closed:
                raise RuntimeError("the scheduler is closed")
            queue = self._queues.setdefault(session_id, deque())
            if not queue and session_id not in self._rotation:
                self._rotation.append(session_id)
            queue.append((job, future, time.perf_counter()))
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
        with self._cond:
            return sum(len(q) for q in self._queues.values())

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()

    def _next(self):
        with self._cond:
            while not self._rotation and not self._closed:
                self._cond.wait()
            if not self._rotation:
                return None
            session_id = self._rotation.popleft()
            queue = self._queues[session_id]
            item = queue.popleft()
            if queue:
                self._rotation.append(session_id)
            else:
                del self._queues[session_id]
            return item

    def _work(self) -> None:
        if self._initializer is not None:
            self._initializer()
        while (item := self._next()) is not None:
            job, future, queued = item
            if not future.set_running_or_notify_cancel():
                continue
            start = time.perf_counter()
            try:
                value = job()
            except BaseException as exc:  # delivered to the waiting session, the worker goes on
                future.set_exception(exc)
            else:
                future.set_result(JobResult(value, start - queued, time.perf_counter() - start))
