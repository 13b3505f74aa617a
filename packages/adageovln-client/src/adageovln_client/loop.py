"""A fixed-rate control loop: execute the current action chunk while the next request is in flight.

Each tick (period `1 / rate_hz`) starts one primitive (0.25 m forward or a 15° turn) with
`execute(action)`. When only `request_ahead` primitives of the chunk are left to start, the loop
captures a frame and sends it with `client.step_async`, so inference overlaps the motion:

- `request_ahead=0`: the frame is captured one tick after the chunk's last primitive started
  (the simulator's semantics: the policy sees the result of every action), and the robot waits
  for the answer before the next primitive: no overlap.
- `request_ahead=1` (default): the frame is captured as the chunk's last primitive starts, so the
  answer usually arrives before the next tick, at the cost of a frame one primitive old.

With `observe_between` (default: the server's metadata says so, a model answering k > 1 actions
per call that streams every frame) the loop also captures the frame after each of a chunk's first
k - 1 primitives, as the next one starts, and sends it with `client.observe_async` (on the same
background thread, so it reaches the server before the next step); that needs `request_ahead=0`,
since an early step frame would take the place of the chunk's last observed one.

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
    `wait_s` (per answer, how long the loop blocked waiting for it), `observed` (frames sent
    between calls)."""

    actions: list[int] = field(default_factory=list)
    requests: int = 0
    observed: int = 0
    stopped: bool = False
    late_ticks: int = 0
    wait_s: list[float] = field(default_factory=list)


def run_fixed_rate(
    client,
    capture: Callable[[], np.ndarray],
    execute: Callable[[int], None],
    *,
    rate_hz: float = 2.0,
    request_ahead: int | None = None,
    observe_between: bool | None = None,
    max_requests: int = 500,
    timeout: float = 30.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> LoopReport:
    """Run one episode (after `client.reset`). `capture()` → `uint8 [H, W, 3]`; `execute(a)`
    starts primitive `a` and returns quickly (the robot's controller completes it within a tick).
    `observe_between` None: the client's metadata says (`observe_between`, false if absent);
    `request_ahead` None: 0 when observing between calls, else 1."""
    if observe_between is None:
        observe_between = bool(getattr(client, "metadata", {}).get("observe_between", False))
    if request_ahead is None:
        request_ahead = 0 if observe_between else 1
    if rate_hz <= 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    if request_ahead < 0:
        raise ValueError(f"request_ahead must be >= 0, got {request_ahead}")
    if observe_between and request_ahead:
        raise ValueError(f"observe_between needs request_ahead=0 (got {request_ahead}): the model streams the frame "
                         "after every primitive, and an early step frame would stand in for the chunk's last one")
    period = 1.0 / rate_hz
    report = LoopReport()
    chunk: deque[int] = deque()
    pending = None
    observing: deque = deque()  # observe answers in flight
    deadline = clock()
    while True:
        if not chunk:
            if pending is None:
                if report.requests >= max_requests:
                    _settle(observing, timeout)
                    return report
                pending = client.step_async(capture())
                report.requests += 1
            start = clock()
            result = pending.result(timeout=timeout)
            _settle(observing, timeout)  # sent before the step, so answered already
            pending = None
            report.wait_s.append(clock() - start)
            if not result.actions:
                raise RuntimeError("the server answered a step with no actions")
            chunk.extend(result.actions)
        elif observe_between:  # the frame after the chunk's previous primitive
            observing.append(client.observe_async(capture()))
            report.observed += 1
        now = clock()
        if now > deadline + 1e-3:
            report.late_ticks += 1
            deadline = now
        action = chunk.popleft()
        execute(action)
        report.actions.append(action)
        if action == STOP:
            _settle(observing, timeout)
            report.stopped = True
            if pending is not None:
                pending.result(timeout=timeout)  # leave the session consistent: no answer in flight
            return report
        if pending is None and len(chunk) < request_ahead and report.requests < max_requests:
            pending = client.step_async(capture())
            report.requests += 1
        deadline += period
        sleep(max(0.0, deadline - clock()))


def _settle(observing: deque, timeout: float) -> None:
    """Wait for the observe answers in flight; a refused frame raises its ServerError here."""
    while observing:
        observing.popleft().result(timeout=timeout)
