"""The command and mode protocol a PX4 client speaks: one implementation for the runtime, the
ground station (:mod:`flightctl.mavlink.gcs`) and the tests.

* :meth:`Offboard.command`: COMMAND_LONG with MAVSDK's retries (time-out, resend with the
  confirmation count raised), answered by the COMMAND_ACK addressed to us.
* :meth:`Offboard.set_mode`: MAV_CMD_DO_SET_MODE with a PX4 custom mode; the HEARTBEAT is the
  truth about the mode, but an accepted change may be trusted until the next HEARTBEAT (PX4
  reports OFFBOARD in a 1 Hz heartbeat, long after it switched).
* :meth:`Offboard.arm` and :meth:`Offboard.take_off`: PX4's temporary refusals right after boot
  (estimator not settled) are retried with back-off.

Knows nothing of sockets: it sends through ``send(msg)`` and reads acknowledgements, mode and
status texts from a :class:`~flightctl.mavlink.telemetry.Telemetry`-like object.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Awaitable, Callable

from flightctl.flight_clock import FlightClock, WallClock
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV


MODE_SHOWN_S = 0.5  # after an accepted mode change, how long to wait for the heartbeat to show it


class CommandRefused(RuntimeError):
    """The vehicle refused (or never answered) a command it must accept (one line)."""


def result_text(result: int | None) -> str:
    """``COMMAND_ACK MAV_RESULT_DENIED`` (or no ACK) for a refusal that came without a STATUSTEXT."""
    if result is None:
        return "no COMMAND_ACK"
    entry = MAV.enums["MAV_RESULT"].get(result)
    return f"COMMAND_ACK {entry.name if entry else result}"


class Offboard:
    """``send(msg)``: frame and send a message; ``tm``: the telemetry (``acks``, ``heartbeat``,
    ``heartbeat_wall_s``, ``statustext``); ``target()``: the vehicle's system id; ``clock``: the
    clock of the arrival times (``heartbeat_wall_s``); ``flight_clock``: what time-outs, back-offs
    and polls run on (:mod:`flightctl.flight_clock`; the wall clock by default)."""

    def __init__(self, send: Callable[[object], object], tm, target: Callable[[], int],
                 clock: Callable[[], float] = time.monotonic, say: Callable[[str], None] = lambda text: None,
                 flight_clock: FlightClock | None = None):
        self.send = send
        self.tm = tm
        self.target = target
        self.clock = clock
        self.say = say
        self.flight_clock = flight_clock or WallClock(clock)
        # the last accepted change: (mode, clock time, the mode before it, heartbeats heard by then)
        self._mode_accepted: tuple[str, float, str, int] | None = None

    def mode(self) -> str:
        """The vehicle's mode: its last heartbeat, unless an accepted mode change is newer.

        The first heartbeat after the acceptance may still show the mode before it: PX4 built it
        before the switch (its heartbeat is 1 Hz) and it arrived after the ACK. It does not undo
        the change; the next one does (a pilot switching straight back is seen a period later).
        """
        hb, accepted = self.tm.heartbeat, self._mode_accepted
        if accepted is not None:
            mode, t, before, n = accepted
            if self.tm.heartbeat_wall_s <= t or (hb.mode == before and self.tm.heartbeats == n + 1):
                return mode
        return hb.mode if hb else ""

    async def command(self, command: int, *params: float, timeout_s: float = 1.0, retries: int = 3) -> int | None:
        """COMMAND_LONG with retries; the MAV_RESULT, or None when no ACK came."""
        for attempt in range(retries):
            self.tm.acks.pop(command, None)
            self.send(codec.command_long(self.target(), command, *params, confirmation=attempt))
            t_end = self.flight_clock.now() + timeout_s
            while self.flight_clock.now() < t_end:
                result = self.tm.acks.pop(command, None)
                if result is not None and result != MAV.MAV_RESULT_IN_PROGRESS:
                    return result
                await self.flight_clock.pause()
        return None

    async def set_mode(self, mode: str, timeout_s: float = 3.0, trust_ack: bool = False) -> bool:
        """Ask for a PX4 mode; True once the heartbeat shows it (or, with ``trust_ack``, once the
        autopilot accepted it)."""
        custom = codec.px4_custom_mode(mode)
        t_end = self.flight_clock.now() + timeout_s
        while self.flight_clock.now() < t_end:
            result = await self.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                        (custom >> 16) & 0xFF, (custom >> 24) & 0xFF, timeout_s=0.5, retries=1)
            if trust_ack and result == MAV.MAV_RESULT_ACCEPTED:
                before = self.tm.heartbeat.mode if self.tm.heartbeat else ""
                self._mode_accepted = (mode, self.clock(), before, self.tm.heartbeats)
                return True
            shown_by = self.flight_clock.now() + MODE_SHOWN_S  # the heartbeat, not the ack, is the truth
            while self.flight_clock.now() < shown_by:
                if self.mode() == mode:
                    return True
                await self.flight_clock.pause()
            if result not in (None, MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_TEMPORARILY_REJECTED):
                return False
        return self.mode() == mode

    async def arm(self, timeout_s: float) -> None:
        """Arm, retrying refusals with back-off (0.5 s doubling to 4 s) for ``timeout_s``."""
        async def attempt(t_end: float) -> int | None:
            if self.tm.heartbeat and self.tm.heartbeat.armed:
                return MAV.MAV_RESULT_ACCEPTED
            return await self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

        await self._until_accepted(attempt, timeout_s, "arming",
                                   lambda reason: f"arming refused for {timeout_s:g} s: {reason}")
        # PX4 shows it in its next 1 Hz heartbeat; a lockstep SITL on a busy machine stretches
        # that second of its time over several of ours (seen: > 3 s, two SITLs beside a CI run)
        await self.wait_for(lambda: self.tm.heartbeat.armed, 10.0, "the armed flag")

    async def take_off(self, timeout_s: float = 30.0) -> None:
        """MAV_CMD_NAV_TAKEOFF to MIS_TAKEOFF_ALT, retrying refusals with back-off (0.5 s doubling to
        4 s) for ``timeout_s`` the way arming is: PX4 denies a take-off for a moment right after boot
        (and a SITL that auto-disarmed before it, COM_DISARM_PRFLT, is armed again first)."""
        async def attempt(t_end: float) -> int | None:
            if not (self.tm.heartbeat and self.tm.heartbeat.armed):
                await self.arm(max(0.0, t_end - self.flight_clock.now()))
            return await self.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)

        await self._until_accepted(attempt, timeout_s, "takeoff",
                                   lambda reason: f"takeoff refused for {timeout_s:g} s ({reason})")

    async def _until_accepted(self, attempt: Callable[[float], Awaitable[int | None]], timeout_s: float, what: str,
                              refused: Callable[[str], str]) -> None:
        """``attempt(t_end)`` (a MAV_RESULT) until accepted, refusals retried with back-off (0.5 s
        doubling to 4 s) for ``timeout_s``; then :class:`CommandRefused` with ``refused(reason)``."""
        backoff, t_end = 0.5, self.flight_clock.now() + timeout_s
        while True:
            n_text = len(self.tm.statustext)
            result = await attempt(t_end)
            if result == MAV.MAV_RESULT_ACCEPTED:
                return
            # PX4 (v1.14+) reports arming-check failures as EVENTs, not STATUSTEXT: name the ACK then
            new_text = self.tm.statustext[n_text:]
            reason = new_text[-1] if new_text else result_text(result)
            if self.flight_clock.now() + backoff > t_end:
                raise CommandRefused(refused(reason))
            self.say(f"{what} refused ({reason}); retrying in {backoff:g} s")
            await self.flight_clock.sleep(backoff)
            backoff = min(backoff * 2, 4.0)

    async def wait_for(self, cond: Callable[[], bool], timeout_s: float, what: str | Callable[[], str],
                       stop: asyncio.Event | None = None) -> None:
        """Wait (this clock) for ``cond``; a time-out names ``what`` (or what it returns then)."""
        t_end = self.flight_clock.now() + timeout_s
        while not cond():
            if stop is not None and stop.is_set():
                raise CommandRefused("stopped")
            if self.flight_clock.now() > t_end:
                text = what() if callable(what) else what
                raise CommandRefused(f"timed out after {timeout_s:g} s waiting for {text}")
            await self.flight_clock.pause()
