"""The supervisor: the only writer of the flight state, like PX4's Commander.

The flight follows a careful pilot's order: connect, (arm and take off), stream setpoints,
wait for a calm hover, switch to OFFBOARD, fly, hand back (hold, then land if asked). The
control loop and the failsafe monitors never change the state themselves: they call
:meth:`Supervisor.end` with an :class:`~flightctl.exits.Exit`, and the state moves only along
the edges in :data:`EDGES`.
"""

from __future__ import annotations

import asyncio
import enum
import math
from typing import Callable

from flightctl.exits import Exit, ExitStatus
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.offboard import CommandRefused, Offboard


class State(enum.Enum):
    CONNECTING = "connecting"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    PRIMING = "priming"
    ENTER_OFFBOARD = "enter-offboard"
    MISSION = "mission"
    FAILSAFE_LEVEL = "failsafe-level"
    HANDING_BACK = "handing-back"
    LANDING = "landing"
    DONE = "done"


S = State
# the allowed transitions; anything else is a bug (RuntimeError), which the app turns into a safe hold
EDGES = {
    S.CONNECTING: {S.ARMING, S.PRIMING, S.HANDING_BACK},
    S.ARMING: {S.TAKEOFF, S.HANDING_BACK},
    S.TAKEOFF: {S.PRIMING, S.HANDING_BACK},
    S.PRIMING: {S.ENTER_OFFBOARD, S.HANDING_BACK},
    S.ENTER_OFFBOARD: {S.MISSION, S.HANDING_BACK},
    S.MISSION: {S.FAILSAFE_LEVEL, S.HANDING_BACK},
    S.FAILSAFE_LEVEL: {S.HANDING_BACK},
    S.HANDING_BACK: {S.LANDING, S.DONE},
    S.LANDING: {S.DONE},
    S.DONE: set(),
}
# states in which the control loop streams setpoints
STREAMING = {S.CONNECTING, S.ARMING, S.TAKEOFF, S.PRIMING, S.ENTER_OFFBOARD, S.MISSION, S.FAILSAFE_LEVEL}


class Supervisor:
    """``setup``: the connection phase (streams, hover thrust, clock check), run after the first
    HEARTBEAT; ``now()``: mission time; ``wall()``: the monotonic clock."""

    def __init__(self, opt, tm, offboard: Offboard, targets, stop: asyncio.Event, now: Callable[[], float],
                 wall: Callable[[], float], say: Callable[[str], None], setup, setpoints_sent: Callable[[], int]):
        self.opt = opt
        self.tm = tm
        self.offboard = offboard
        self.targets = targets
        self.stop = stop
        self.now = now
        self.wall = wall
        self.say = say
        self.setup = setup
        self.setpoints_sent = setpoints_sent
        self.state = S.CONNECTING
        self.exit: Exit | None = None
        self.halt = asyncio.Event()  # set by a signal or an early end: every wait of the flight gives up
        self.transitions: list[tuple[float, State, State]] = []
        self._failsafe_since_wall_s: float | None = None

    # -- the only writers of the state -------------------------------------------------------
    def _enter(self, state: State) -> None:
        if state is self.state:
            return
        if state not in EDGES[self.state]:
            raise RuntimeError(f"flight state {self.state.value} -> {state.value} is not allowed")
        self.say(f"{self.state.value} -> {state.value}")
        self.transitions.append((self.now(), self.state, state))
        self.state = state

    def _advance(self, state: State) -> None:
        """The flight's next step, unless it already ended (a command or a task ended it meanwhile)."""
        if self.exit is not None:
            raise CommandRefused(self.exit.reason)
        self._enter(state)

    def on_signal(self) -> None:
        """SIGINT/SIGTERM: hold, then land, from wherever the flight is."""
        self.stop.set()
        self.halt.set()

    def end(self, exit_: Exit) -> None:
        """A monitor, the control loop, a command or a task ended the flight: the first reason wins."""
        if self.exit is None:
            self.exit = exit_
        self.halt.set()
        if self.state in (S.HANDING_BACK, S.LANDING, S.DONE):
            return
        if exit_.status.action == "level" and self.state is S.MISSION:
            self._failsafe_since_wall_s = self.wall()  # wall time: the vehicle's clock is what went silent
            self._enter(S.FAILSAFE_LEVEL)
        else:
            self._enter(S.HANDING_BACK)

    @property
    def streaming(self) -> bool:
        return self.state in STREAMING

    # -- the flight ---------------------------------------------------------------------------
    async def fly(self) -> None:
        try:
            await self._connect()
            if self.opt.takeoff_alt_m is not None:
                await self._arm_and_take_off()
            await self._enter_offboard()
            await self._fly_targets()
        except CommandRefused as exc:  # (when the flight already ended, the first reason stays)
            self.end(Exit(ExitStatus.STOPPED_BY_SIGNAL) if self.stop.is_set() else Exit(ExitStatus.NOT_FLOWN, str(exc)))
        await self.finish()

    async def _connect(self) -> None:
        await self.offboard.wait_for(lambda: self.tm.heartbeat is not None, self.opt.connect_timeout_s,
                                     self.setup.no_vehicle_text, self.halt)
        hb = self.tm.heartbeat
        self.say(f"vehicle {hb.system_id}: autopilot {hb.autopilot}, type {hb.vehicle_type}, mode {hb.mode}")
        await self.setup.connected(self.offboard, self.halt)

    async def _arm_and_take_off(self) -> None:
        self._advance(S.ARMING)
        alt = self.opt.takeoff_alt_m
        self.offboard.send(codec.param_set(self.offboard.target(), "MIS_TAKEOFF_ALT", alt))
        await self.offboard.arm(self.opt.arm_timeout_s)
        self._advance(S.TAKEOFF)
        await self.offboard.take_off()
        # PX4's take-off altitude is over home; right after boot the estimator's z origin can sit
        # off the ground (seen: 0.8 m), so accept the height over where we armed as well
        z_armed = self.tm.position.z_m if self.tm.position is not None else 0.0

        def climbed() -> bool:
            z = self.tm.position.z_m
            return max(-z, z_armed - z) > 0.9 * alt

        await self.offboard.wait_for(lambda: climbed() and self.offboard.mode() == "AUTO.LOITER", 60.0,
                                     lambda: f"takeoff to {alt:g} m (at {-self.tm.position.z_m:.1f} m, "
                                             f"mode {self.offboard.mode()})", self.halt)

    async def _enter_offboard(self) -> None:
        self._advance(S.PRIMING)
        # PX4 refuses OFFBOARD unless setpoints already stream; stream for prime_s first
        t0 = self.now()
        await self.offboard.wait_for(lambda: self.setpoints_sent() > 0 and self.now() - t0 >= self.opt.prime_s, 30.0,
                                     "setpoints to stream", self.halt)
        # like a pilot, take over a settled hover: the autopilot's hold may still be braking
        # after take-off (or fighting a gust); give it up to settle_timeout_s
        settled_since, t_end = None, self.now() + self.opt.settle_timeout_s
        while self.now() < t_end and not self.halt.is_set():
            p = self.tm.position
            calm = p is not None and math.hypot(p.vn_mps, p.ve_mps) < self.opt.settle_speed_mps
            settled_since = (settled_since if settled_since is not None else self.now()) if calm else None
            if settled_since is not None and self.now() - settled_since >= 1.0:
                break
            await asyncio.sleep(0.01)
        self._advance(S.ENTER_OFFBOARD)
        if not await self.offboard.set_mode("OFFBOARD", self.opt.offboard_timeout_s, trust_ack=True):
            reason = self.tm.statustext[-1] if self.tm.statustext else "no reason given"
            raise CommandRefused(f"the vehicle did not enter OFFBOARD ({reason})")
        p = self.tm.position
        self.targets.start(self.now(), (p.x_m, p.y_m))
        self._advance(S.MISSION)
        self.say(f"OFFBOARD: flying {self.targets.describe()}")

    async def _fly_targets(self) -> None:
        while self.state is S.MISSION:
            ended = Exit(ExitStatus.STOPPED_BY_SIGNAL) if self.stop.is_set() else self.targets.finished(self.now())
            if ended is not None:
                self.end(ended)
            await asyncio.sleep(0.005)
        while self.state is S.FAILSAFE_LEVEL:
            if self.wall() - self._failsafe_since_wall_s >= self.opt.failsafe_level_s:
                self._enter(S.HANDING_BACK)
            await asyncio.sleep(0.005)

    async def finish(self) -> None:
        """Hand control back: hold, then land if asked; never fight a pilot who took over."""
        if self.state is S.DONE:
            return
        if self.exit is None:
            self.end(Exit(ExitStatus.STOPPED_BY_SIGNAL if self.stop.is_set() else ExitStatus.NOT_FLOWN))
        self._enter(S.HANDING_BACK)
        action = self.exit.status.action
        armed = self.tm.heartbeat is not None and self.tm.heartbeat.armed
        if action != "release" and armed:
            if self.offboard.mode() in ("OFFBOARD", ""):
                await self.offboard.set_mode("AUTO.LOITER", 3.0)
            if action == "land-now" or (action == "land" and self.opt.land_at_end) or self.stop.is_set():
                self._enter(S.LANDING)
                if await self.offboard.set_mode("AUTO.LAND", 3.0):
                    await self._wait_landed()
        self._enter(S.DONE)

    async def _wait_landed(self) -> None:
        t_end = self.wall() + self.opt.land_timeout_s
        while self.wall() < t_end:
            hb = self.tm.heartbeat
            if (hb and not hb.armed) or self.tm.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND:
                return
            if self.offboard.mode() not in ("AUTO.LAND", "AUTO.LOITER"):
                return  # someone else is flying it now
            await asyncio.sleep(0.05)
