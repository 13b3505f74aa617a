"""A fixed-rate control loop: execute the current action chunk while the next request is in flight.

Each tick (period `1 / rate_hz`) starts one primitive (0.25 m forward or a 15° turn) with
`execute(action)`. When only `request_ahead` primitives of the chunk are left to start, the loop
captures a frame and sends it with `client.step_async`, so inference overlaps the motion:

- `request_ahead=0`: the frame is captured one tick after the chunk's last primitive started
  (the simulator's semantics: the policy sees the result of every action), and the robot waits
  for the answer before the next primitive: no overlap.
- `request_ahead=1` (default): the frame is captured as the chunk's last primitive starts, so the
  answer usually arrives before the next tick, at the cost of a frame one primitive old.

The loop ends at STOP (which is executed) or after `max_requests` requests.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from adageovln_client.protocol import STOP


@dataclass
class LoopReport:
    """What a run did: `actions` executed in order, `requests` sent, `stopped` (STOP seen),
    `late_ticks` (ticks that started after their deadline because the answer was not back),
    `wait_s` (per answer, how long the loop blocked waiting for it)."""

    actions: list[int] = field(default_factory=list)
    requests: int = 0
    stopped: bool = False
    late_ticks: int = 0
    wait_s: list[float] = field(default_factory=list)


def run_fixed_rate(
    client,
    capture: Callable[[], np.ndarray],
    execute: Callable[[int], None],
    *,
    rate_hz: float = 2.0,
    request_ahead: int = 1,
    max_requests: int = 500,
    timeout: float = 30.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopReport:
    """Run one episode (after `client.reset`). `capture()` → `uint8 [H, W, 3]`; `execute(a)`
    starts primitive `a` and returns quickly (the robot's controller completes it within a tick)."""
    if rate_hz <= 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if request_ahead < 0:
        raise ValueError(f"request_ahead must be >= 0, got {request_ahead}")
    period = 1.0 / rate_hz
    report = LoopReport()
    chunk: deque[int] = deque()
    pending = None
    deadline = clock()
    while True:
        if not chunk:
            if pending is None:
                if report.requests >= max_requests:
                    return report
                pending = client.step_async(capture())
                report.requests += 1
            start = clock()
            result = pending.result(timeout=timeout)
            pending = None
            report.wait_s.append(clock() - start)
            if not result.actions:
                raise RuntimeError("the server answered a step with no actions")
            chunk.extend(result.actions)
        now = clock()
        if now > deadline + 1e-3:
            report.late_ticks += 1
            deadline = now
        action = chunk.popleft()
        execute(action)
        report.actions.append(action)
        if action == STOP:
            report.stopped = True
            if pending is not None:
                pending.result(timeout=timeout)  # leave the session consistent: no answer in flight
            return report
        if pending is None and len(chunk) < request_ahead and report.requests < max_requests:
            pending = client.step_async(capture())
            report.requests += 1
        deadline += period
        sleep(max(0.0, deadline - clock()))
