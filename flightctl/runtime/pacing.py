"""The control loop's three clocks behind one interface: ``async for tick in pacer``.

* :class:`WallPacer`: 50 Hz on absolute deadlines of the monotonic clock (a vehicle, PX4 at
  real time). Sleeps coarsely on the event loop, then a short precise wait; missed periods are
  counted as overruns and skipped, never burst.
* :class:`VehicleClockPacer` (``vehicle``): one tick per period of the vehicle's
  ``time_boot_ms`` (PX4 in lockstep at a speed factor), on its ATTITUDE samples, thinned to the
  loop rate by :class:`SampleCredit`.
* :class:`VehicleClockPacer` (``lockstep``): one tick per lockstep batch of our SITL (its
  SYSTEM_TIME); the SITL waits for our setpoint before it steps.

On the vehicle's clocks a lost trigger (a corrupt datagram) is recovered after a short wall
time if newer telemetry arrived, and a silent vehicle still gets ticks while ``silent_ticks()``
says they matter (the stale-telemetry failsafe must run).
"""

from __future__ import annotations

import asyncio
import collections
import time
from dataclasses import dataclass, field
from typing import Callable

from flightctl.waits import wait_set


@dataclass(frozen=True)
class Tick:
    wall_s: float  # when the tick runs (monotonic)
    deadline_s: float  # when it was due (wall pacing), or when its trigger arrived
    trigger_wall_s: float  # arrival of the telemetry that caused it (latency reference)


@dataclass
class PacerStats:
    ticks: int = 0
    overruns: int = 0  # whole periods missed (wall pacing)
    recovered_ticks: int = 0  # ticks run without their trigger (vehicle clocks)
    skipped_periods: int = 0  # vehicle clocks: periods of the vehicle's time that passed without a tick
    lateness_s: collections.deque = field(default_factory=lambda: collections.deque(maxlen=3000))


class WallPacer:
    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic, precise_wait_s: float = 0.0015):
        self.period_s = period_s
        self.clock = clock
        self.precise_wait_s = precise_wait_s
        self.stats = PacerStats()
        self._stopped = False

    def stop(self) -> None:
        self._stopped = True

    async def __aiter__(self):
        period, t0, k = self.period_s, self.clock(), 0
        while not self._stopped:
            k += 1
            deadline = t0 + k * period
            coarse = deadline - self.clock() - self.precise_wait_s
            if coarse > 0:
                await asyncio.sleep(coarse)
            rest = deadline - self.clock()
            if rest > 0:
                time.sleep(rest)  # the last 1.5 ms blocking: the event loop's timer is too coarse
            now = self.clock()
            if now - deadline > period:  # missed whole periods: count them, do not burst
                missed = int((now - deadline) / period)
                self.stats.overruns += missed
                k += missed
            self.stats.lateness_s.append(now - deadline)
            self.stats.ticks += 1
            yield Tick(now, deadline, now)


class SampleCredit:
    """Which of the vehicle's samples start a tick: a token bucket on the vehicle's clock.

    Credit grows by one per ``period_s`` of sample time (at most ``cap``); a sample whose credit
    reaches ``threshold`` ticks and spends one. A stream at the loop rate with jitter ticks on
    every sample (PX4 in lockstep sends ATTITUDE at 16, 20 or 24 ms: aligning ticks to a fixed
    grid of period boundaries instead skipped a third of the periods, since a sample 12 ms before a
    boundary and the next 12 ms after it are both "the other boundary's"); a faster stream is
    thinned to the loop rate on average; two ticks are never closer than
    ``threshold - (cap - 1)`` periods, so a burst of samples is never a burst of ticks.
    Pure: vehicle times in, decisions out.
    """

    def __init__(self, period_s: float, threshold: float = 0.7, cap: float = 1.2):
        if not 0.0 < threshold <= 1.0 or not 1.0 <= cap < 1.0 + threshold:
            raise ValueError(f"credit threshold {threshold} and cap {cap}: need 0 < threshold <= 1 <= cap < 1 + threshold")
        self.period_s = period_s
        self.threshold = threshold
        self.cap = cap
        self._credit = cap
        self._t_s: float | None = None  # vehicle time the credit is counted at

    def _credit_at(self, time_boot_s: float) -> float:
        if self._t_s is None or time_boot_s < self._t_s:  # the first sample, or the vehicle rebooted
            return self.cap
        return min(self.cap, self._credit + (time_boot_s - self._t_s) / self.period_s)

    def ready(self, time_boot_s: float) -> bool:
        """Whether a sample at this vehicle time starts a tick."""
        return self._credit_at(time_boot_s) >= self.threshold - 1e-9

    def spend(self, time_boot_s: float) -> None:
        """A tick ran on the vehicle's state at this time (a ready sample or a recovered tick)."""
        self._credit = self._credit_at(time_boot_s) - 1.0
        self._t_s = time_boot_s


class VehicleClockPacer:
    """``mode``: ``vehicle`` (ATTITUDE samples) or ``lockstep`` (SYSTEM_TIME batches).

    Feed it with :meth:`on_attitude` / :meth:`on_batch` (the telemetry reader's hooks).
    ``vehicle_time()`` is the newest vehicle time seen; ``last_heard_wall()`` the arrival of the
    newest attitude or position; ``silent_ticks()`` whether a silent vehicle still needs ticks.
    """

    def __init__(self, mode: str, period_s: float, vehicle_time: Callable[[], float],
                 last_heard_wall: Callable[[], float], silent_ticks: Callable[[], bool], stale_wall_s: float,
                 clock: Callable[[], float] = time.monotonic):
        if mode not in ("vehicle", "lockstep"):
            raise ValueError(f"pacing on the vehicle's clock is 'vehicle' or 'lockstep', not {mode!r}")
        self.mode = mode
        self.period_s = period_s
        self.vehicle_time = vehicle_time
        self.last_heard_wall = last_heard_wall
        self.silent_ticks = silent_ticks
        self.stale_wall_s = stale_wall_s
        self.clock = clock
        self.stats = PacerStats()
        self._event = asyncio.Event()
        self._trigger_wall_s = 0.0
        self.credit = SampleCredit(period_s)  # vehicle mode: which ATTITUDE samples tick
        self._last_tick_vehicle_s = float("-inf")  # vehicle time of the last tick (or batch)
        self._last_yield_vehicle_s: float | None = None
        self._stopped = False

    def stop(self) -> None:
        self._stopped = True
        self._event.set()

    def on_attitude(self, time_boot_s: float, arrival_s: float) -> None:
        if self.mode == "vehicle" and self.credit.ready(time_boot_s):
            self._trigger(arrival_s)

    def on_batch(self, time_boot_s: float, arrival_s: float) -> None:
        # one tick per lockstep batch; a periodic SYSTEM_TIME of the same instant is no new batch
        if self.mode == "lockstep" and time_boot_s > self._last_tick_vehicle_s:
            self._last_tick_vehicle_s = time_boot_s
            self._trigger(arrival_s)

    def _trigger(self, arrival_s: float) -> None:
        self._trigger_wall_s = arrival_s
        self._event.set()

    async def __aiter__(self):
        recovery_s = min(0.05, self.stale_wall_s / 2)
        while not self._stopped:
            # a trigger that came as the wait timed out (a busy event loop runs both in one turn) is
            # ticked on, not a recovery (which would tick its sample twice)
            if not await wait_set(self._event, recovery_s):
                now = self.clock()
                newer = self.vehicle_time() > self._last_tick_vehicle_s
                silent = now - self.last_heard_wall() > self.stale_wall_s
                # a silent vehicle matters only while we stream (the stale failsafe); after the
                # hand-back a locked SITL waits for nobody and there is nothing new to record
                if not self._stopped and (newer or (silent and self.silent_ticks())):
                    self._last_tick_vehicle_s = max(self._last_tick_vehicle_s, self.vehicle_time())
                    if self.mode == "vehicle" and newer:
                        self.credit.spend(self.vehicle_time())
                    self.stats.recovered_ticks += int(newer)
                    self._count_skips()
                    yield Tick(now, now, now)
                continue
            self._event.clear()
            if self._stopped:
                return
            if self.mode == "lockstep":
                await asyncio.sleep(0)  # the flight's waits woken by this batch act before its tick answers it
            if self.mode == "vehicle":
                t = self.vehicle_time()
                if t <= self._last_tick_vehicle_s:
                    continue  # nothing newer than the last tick's state: its sample already ticked
                self.credit.spend(t)
                self._last_tick_vehicle_s = t
            self._count_skips()
            now = self.clock()
            self.stats.lateness_s.append(now - self._trigger_wall_s)  # from the telemetry that caused it
            yield Tick(now, self._trigger_wall_s, self._trigger_wall_s)

    def _count_skips(self) -> None:
        """Count this tick, and the periods of vehicle time since the last one that had none (a lost
        batch, a lockstep time-out): no period goes missing unseen."""
        self.stats.ticks += 1
        t = self.vehicle_time()
        if self._last_yield_vehicle_s is not None:
            self.stats.skipped_periods += max(0, round((t - self._last_yield_vehicle_s) / self.period_s) - 1)
        self._last_yield_vehicle_s = t


def make_pacer(clock_mode: str, period_s: float, tm, silent_ticks: Callable[[], bool], stale_wall_s: float,
               clock: Callable[[], float] = time.monotonic, precise_wait_s: float = 0.0015):
    """The pacer for ``--clock wall|vehicle|lockstep`` over the telemetry ``tm``."""
    if clock_mode == "wall":
        return WallPacer(period_s, clock, precise_wait_s)
    return VehicleClockPacer(clock_mode, period_s, lambda: tm.vehicle_time_s,
                             lambda: max(tm.attitude_wall_s, tm.position_wall_s), silent_ticks, stale_wall_s, clock)
