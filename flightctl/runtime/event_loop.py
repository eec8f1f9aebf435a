"""The event loop a flight runs on: asyncio's, polling briefly before it sleeps when it flies in lockstep.

On the vehicle's wall clock the loop sleeps between ticks (a companion computer's core is not ours to
burn). In lockstep with the SITL the vehicle waits for every answer, so how fast a flight simulates is
the round trip: a batch's terminator wakes us, our setpoint wakes the SITL. Waking a process that
sleeps in epoll costs tens of microseconds on a virtual machine (the idle core leaves its halt), about
as long as the answer takes; :class:`PollingSelector` polls for ``poll_s`` before it sleeps, so a
datagram that comes that soon is read by a core that is still awake. Measured on the 2-core
development VM, steps missions: 1.2-1.4x the closed-loop speed with the SITL polling too
(:data:`sitl.runner.LOCKSTEP_SPIN_S`), nothing without it.
"""

from __future__ import annotations

import asyncio
import os
import selectors
import time

LOCKSTEP_POLL_S = 0.001  # at most this long awake per wait: the SITL's step takes ~0.2-0.3 ms


class PollingSelector(selectors.DefaultSelector):
    """asyncio's selector, polling up to ``poll_s`` (wall) before a wait that would sleep.

    ``sched_yield`` between polls gives the core to any other runnable process; a wait asyncio asks
    to be shorter than ``poll_s`` polls only that long."""

    def __init__(self, poll_s: float):
        super().__init__()
        self.poll_s = poll_s

    def select(self, timeout: float | None = None):
        if timeout is not None and timeout <= 0:
            return super().select(timeout)
        start = time.perf_counter()
        end = start + (self.poll_s if timeout is None else min(self.poll_s, timeout))
        while True:
            ready = super().select(0)
            if ready:
                return ready
            now = time.perf_counter()
            if now >= end:
                break
            os.sched_yield()
        return super().select(None if timeout is None else max(0.0, timeout - (now - start)))


def poll_s_for(clock: str) -> float:
    """How long a flight on ``clock`` polls before it sleeps: only in lockstep, with a core to spare."""
    return LOCKSTEP_POLL_S if clock == "lockstep" and len(os.sched_getaffinity(0)) >= 2 else 0.0


def run_flight(coro, clock: str):
    """``asyncio.run(coro)`` on the event loop for ``clock`` (polling in lockstep)."""
    poll_s = poll_s_for(clock)
    if poll_s <= 0.0:
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(PollingSelector(poll_s))) as runner:
        return runner.run(coro)
