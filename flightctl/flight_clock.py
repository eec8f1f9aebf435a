"""The clock a flight's waits run on: time-outs, back-offs and polls of the set-up, the mode changes
and the hand-back (one place for it).

* :class:`WallClock` (a vehicle, or PX4 paced on its own clock): the monotonic clock; a poll is 10 ms.
* :class:`LockstepClock` (``--clock lockstep`` with the in-repo SITL): the vehicle's clock. A poll
  ends at the next lockstep batch, woken before that batch's tick answers it, so every decision of
  the set-up (arm, take-off, OFFBOARD, their time-outs and back-offs) falls on a batch and is sent
  before the step it acts in: one seed, one flight, row for row. When the batches stop (a dead
  SITL) the wall clock counts after ``grace_wall_s``, so no wait hangs on a clock that stands still.
"""

from __future__ import annotations

import asyncio
import time
from typing import Callable, Protocol

WALL_POLL_S = 0.01


class FlightClock(Protocol):
    def now(self) -> float:
        """Seconds on this clock."""

    async def pause(self) -> None:
        """Until there may be something new to look at."""

    async def sleep(self, duration_s: float) -> None:
        """``duration_s`` on this clock."""

    async def until(self, condition: Callable[[], bool]) -> None:
        """Until ``condition()`` holds, looked at when a :meth:`pause` would end (the same decisions)."""


class WallClock:
    def __init__(self, wall: Callable[[], float] = time.monotonic):
        self.wall = wall

    def now(self) -> float:
        return self.wall()

    async def pause(self) -> None:
        await asyncio.sleep(WALL_POLL_S)

    async def sleep(self, duration_s: float) -> None:
        await asyncio.sleep(duration_s)

    async def until(self, condition: Callable[[], bool]) -> None:
        while not condition():
            await self.pause()


class LockstepClock:
    """``vehicle_time()``: the vehicle's clock (s); :meth:`on_batch` is called as each lockstep
    batch ends (its SYSTEM_TIME), before the batch's tick."""

    def __init__(self, vehicle_time: Callable[[], float], wall: Callable[[], float] = time.monotonic,
                 grace_wall_s: float = 1.0, poll_wall_s: float = 0.05):
        self.vehicle_time = vehicle_time
        self.wall = wall
        self.grace_wall_s = grace_wall_s
        self.poll_wall_s = poll_wall_s  # a poll's wall time-out: stop flags are seen without batches
        self._waiters: list[asyncio.Future] = []  # pause(): the next batch
        self._sleepers: list[tuple[float, asyncio.Future]] = []  # sleep(): the batch that reaches a time
        self._conditions: list[tuple[Callable[[], bool], asyncio.Future]] = []  # until(): the batch it holds at
        self._last_batch_wall = wall()
        self._silent_s = 0.0  # wall time counted so far while the batches had stopped

    def on_batch(self) -> None:
        now = self.wall()
        self._silent_s += max(0.0, now - self._last_batch_wall - self.grace_wall_s)
        self._last_batch_wall = now
        if self._waiters:
            waiters, self._waiters = self._waiters, []
            for f in waiters:
                _resolve(f)
        if self._sleepers:
            t = self.now()
            due = [e for e in self._sleepers if e[0] <= t]
            if due:
                self._sleepers = [e for e in self._sleepers if e[0] > t]
                for _, f in due:
                    _resolve(f)
        if self._conditions:
            waiting = []
            for condition, f in self._conditions:
                if f.done():
                    continue  # its wall poll ended it
                try:
                    holds = condition()
                except Exception:  # noqa: BLE001 - the waiting task looks again and meets the error itself
                    holds = True
                if holds:
                    _resolve(f)
                else:
                    waiting.append((condition, f))
            self._conditions = waiting

    def now(self) -> float:
        silent = max(0.0, self.wall() - self._last_batch_wall - self.grace_wall_s)
        return self.vehicle_time() + self._silent_s + silent

    async def pause(self) -> None:
        # awaited directly, the future wakes its task in the loop turn after on_batch, ahead of the
        # tick (which waits on an event through wait_for: a turn later); a time-out only when no
        # batch comes, and the state looked at is then unchanged
        await self._woken(self._waiters.append, self.poll_wall_s)

    async def until(self, condition: Callable[[], bool]) -> None:
        # the same decisions as ``while not condition(): await self.pause()``, but the condition is
        # looked at in on_batch, so a batch that leaves it false wakes no task: a flight's mission
        # waits on its state like this for every batch, and that wake-up cost 3-17 us of a ~300 us
        # lockstep period (median; an in-flight A/B, the two ways alternating every 50 ticks)
        while not condition():
            await self._woken(lambda f: self._conditions.append((condition, f)), self.poll_wall_s)

    async def sleep(self, duration_s: float) -> None:
        # woken by the batch that reaches t_end (not by every batch before it), or by the wall
        # clock's poll when no batch comes
        t_end = self.now() + duration_s
        while self.now() < t_end:
            await self._woken(lambda f: self._sleepers.append((t_end, f)), max(self.poll_wall_s, duration_s))

    @staticmethod
    async def _woken(register: Callable[[asyncio.Future], None], timeout_wall_s: float) -> None:
        """Until on_batch resolves the future ``register`` hands it, or ``timeout_wall_s`` of wall time."""
        loop = asyncio.get_running_loop()
        f = loop.create_future()
        register(f)
        timer = loop.call_later(timeout_wall_s, _resolve, f)
        try:
            await f
        finally:
            timer.cancel()


def _resolve(f: asyncio.Future) -> None:
    if not f.done():
        f.set_result(None)


def flight_clock(clock_mode: str, vehicle_time: Callable[[], float],
                 wall: Callable[[], float] = time.monotonic) -> WallClock | LockstepClock:
    """The flight clock for ``--clock wall|vehicle|lockstep``."""
    return LockstepClock(vehicle_time, wall) if clock_mode == "lockstep" else WallClock(wall)
