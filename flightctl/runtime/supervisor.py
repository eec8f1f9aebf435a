"""The supervisor: the only writer of the flight state, and the only one who decides, like PX4's
Commander.

Two ways into a flight (:mod:`flightctl.runtime.engagement`):

* ``auto``: connect, (arm and take off), stream setpoints, wait for a calm hover, switch to
  OFFBOARD, fly, hand back (hold, then land if asked). Only with a take-off or on an armed,
  airborne vehicle; otherwise nothing is flown and neither the mode nor the arming is touched.
* ``pilot``: connect, stream bumpless setpoints and wait; fly from the tick in which the pilot
  (or a ground station) is seen selecting OFFBOARD; never arm, never select OFFBOARD, never land
  unless told to by a live command.

Once per control tick :meth:`Supervisor.review` reads one :class:`~flightctl.runtime.failsafes.Observation`
at one ``now``: it runs the failsafe monitors of the state (from ``enter-offboard`` on), the
pilot's engagement, the mission's end, a signal, the level phase's timer and the hand-back's
level stream. The control loop only reads the state (once per tick) and what the supervisor
decided; the asynchronous steps (commands to the vehicle) are :meth:`fly` and :meth:`finish`.
The state moves only along :data:`EDGES`.
"""

from __future__ import annotations

import asyncio
import enum
import math
from typing import Callable

from flightctl.exits import Exit, ExitStatus
from flightctl.flight_clock import WallClock
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.offboard import CommandRefused, Offboard
from flightctl.runtime import failsafes
from flightctl.runtime.engagement import PilotEngagement, TakeoffWatch, auto_refusal, vehicle_readiness


class State(enum.Enum):
    CONNECTING = "connecting"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    PRIMING = "priming"
    WAITING = "waiting"  # pilot: streaming bumpless setpoints until the pilot selects OFFBOARD
    ENTER_OFFBOARD = "enter-offboard"
    MISSION = "mission"
    FAILSAFE_LEVEL = "failsafe-level"
    HANDING_BACK = "handing-back"
    LANDING = "landing"
    DONE = "done"


S = State
# the allowed transitions; anything else is a bug (RuntimeError), which the app turns into a safe hold
EDGES = {
    S.CONNECTING: {S.ARMING, S.PRIMING, S.WAITING, S.HANDING_BACK, S.DONE},
    S.ARMING: {S.TAKEOFF, S.HANDING_BACK},
    S.TAKEOFF: {S.PRIMING, S.HANDING_BACK},
    S.PRIMING: {S.ENTER_OFFBOARD, S.HANDING_BACK, S.DONE},
    S.WAITING: {S.MISSION, S.DONE},
    S.ENTER_OFFBOARD: {S.MISSION, S.HANDING_BACK},
    S.MISSION: {S.FAILSAFE_LEVEL, S.HANDING_BACK},
    S.FAILSAFE_LEVEL: {S.HANDING_BACK},
    S.HANDING_BACK: {S.LANDING, S.DONE},
    S.LANDING: {S.DONE},
    S.DONE: set(),
}
# states in which the control loop may stream setpoints (what it streams: control_loop.POLICIES)
STREAMING = {S.CONNECTING, S.ARMING, S.TAKEOFF, S.PRIMING, S.WAITING, S.ENTER_OFFBOARD, S.MISSION,
             S.FAILSAFE_LEVEL, S.HANDING_BACK}
# states in which flightctl has (or is taking) the vehicle: the failsafe monitors run
MONITORED = {S.ENTER_OFFBOARD, S.MISSION}


def build_monitors(opt, leash) -> dict[State, list]:
    """The failsafe monitors of each monitored state (shared objects: their timers carry over)."""
    stale = failsafes.StaleTelemetry(opt.stale_s, opt.stale_wall, opt.clock != "wall")
    lost = failsafes.PositionLost(opt.rtk_loss_limit_s, opt.velocity_loss_limit_s)
    leashed = failsafes.LeashBroken(leash)
    # with PX4's own velocity loop flying, our attitude output and tilt limit say nothing about the vehicle
    law = [] if opt.velocity_command else [failsafes.TiltSaturated(opt.tilt_saturated_s),
                                           failsafes.EstimateDiverging(opt.divergence_mps, opt.divergence_s),
                                           failsafes.VehicleSaturated()]
    return {S.ENTER_OFFBOARD: [stale, lost, leashed],
            S.MISSION: [stale, failsafes.ModeTaken(), lost, leashed, *law]}


class SetpointCount:
    """How many setpoints the control loop sent (the supervisor primes on it; the loop counts)."""

    def __init__(self):
        self.sent = 0
        self.dropped_stale = 0


class Supervisor:
    """``setup``: the connection phase (streams, hover thrust, clock check), run after the first
    HEARTBEAT; ``now()``: mission time; ``flight_clock``: what its timers and waits run on (the
    wall clock on a vehicle, the vehicle's in lockstep: :mod:`flightctl.flight_clock`; ``now()`` of
    it where a plain callable is given); ``leash``: the envelope's
    leash; ``sent``: the loop's :class:`SetpointCount`."""

    def __init__(self, opt, tm, offboard: Offboard, targets, setup, leash, sent: SetpointCount,
                 now: Callable[[], float], flight_clock, say: Callable[[str], None],
                 on_engaged: Callable[[], None] | None = None):
        self.opt = opt
        self.tm = tm
        self.offboard = offboard
        self.targets = targets
        self.setup = setup
        self.leash = leash
        self.sent = sent
        self.now = now
        self.flight_clock = flight_clock if hasattr(flight_clock, "pause") else WallClock(flight_clock)
        self.say = say
        self.on_engaged = on_engaged  # flightctl has the vehicle now (serve keeps the run folder)
        self.state = S.CONNECTING
        self.exit: Exit | None = None
        self.stop = asyncio.Event()  # a signal: stop the flight the safe way
        self.halt = asyncio.Event()  # a signal or an early end: every wait of the flight gives up
        self.transitions: list[tuple[float, State, State]] = []
        self.monitors = build_monitors(opt, leash)
        self.pilot = PilotEngagement()
        self.engaged = False  # flightctl asked for (auto) or was given (pilot) OFFBOARD: it must hand back
        self.took_off = False  # flightctl armed or launched the vehicle (auto --takeoff): a stop lands it
        self.waiting_stream = False  # WAITING: stream at all (not while another program's OFFBOARD flies it)
        self.waiting_idle = True  # WAITING: the vehicle is disarmed or landed (stream the idle setpoint)
        self.engage_point_ne_m: tuple[float, float] | None = None
        self.stale_events = 0
        self.hand_back_streams = False  # HANDING_BACK: still stream level (the vehicle is still in OFFBOARD)
        self._failsafe_since_s: float | None = None  # (flight clock)
        self._handing_back_since_s: float | None = None

    # -- the only writers of the state -------------------------------------------------------
    def _enter(self, state: State) -> None:
        if state is self.state:
            return
        if state not in EDGES[self.state]:
            raise RuntimeError(f"flight state {self.state.value} -> {state.value} is not allowed")
        self.say(f"{self.state.value} -> {state.value}")
        self.transitions.append((self.now(), self.state, state))
        self.state = state
        if state is S.FAILSAFE_LEVEL:
            # the flight clock: a silent vehicle's clock stands still, the flight clock then goes on
            self._failsafe_since_s = self.flight_clock.now()
        elif state is S.HANDING_BACK:
            self._handing_back_since_s = self.flight_clock.now()
            self.hand_back_streams = self.engaged and self.offboard.mode() == "OFFBOARD"

    def _advance(self, state: State) -> None:
        """The flight's next step, unless it already ended (a command or a task ended it meanwhile)."""
        if self.exit is not None:
            raise CommandRefused(self.exit.reason)
        self._enter(state)

    def _take_control(self, position_ne_m: tuple[float, float]) -> None:
        """From here on flightctl flies: the mission's clock and the leash start where the vehicle is."""
        self.engage_point_ne_m = position_ne_m
        self.targets.start(self.now(), position_ne_m)
        if self.on_engaged is not None:
            self.on_engaged()

    def on_signal(self) -> None:
        """SIGINT/SIGTERM: hand back (and, in auto, land), from wherever the flight is."""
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
            self._enter(S.FAILSAFE_LEVEL)
        elif self.engaged or self.took_off:
            self._enter(S.HANDING_BACK)
        # before flightctl took anything: finish() ends the flight without touching the vehicle

    @property
    def streaming(self) -> bool:
        return self.state in STREAMING

    # -- once per tick: the one place that decides -----------------------------------------
    def review(self, now_s: float, obs: failsafes.Observation) -> None:
        """The tick's decisions, on its one observation at its one ``now``."""
        state = self.state
        if state in MONITORED:
            ended = failsafes.check(self.monitors[state], now_s, obs)
            if ended is not None:
                self.stale_events += int(ended.status.action == "level")  # stale or lost: both level first
                self.end(ended)
        if self.state is S.WAITING:
            self._review_waiting(obs)
        elif self.state is S.MISSION:
            ended = self.targets.finished(now_s)
            if ended is not None:
                self.end(ended)
        elif self.state is S.FAILSAFE_LEVEL:
            if self.flight_clock.now() - self._failsafe_since_s >= self.opt.failsafe_level_s:
                self._enter(S.HANDING_BACK)
        if self.state is S.HANDING_BACK:
            # never leave the last setpoint in force: level until the heartbeat shows another mode
            in_offboard = self.offboard.mode() == "OFFBOARD"
            patience = self.flight_clock.now() - self._handing_back_since_s < self.opt.handback_stream_s
            self.hand_back_streams = self.hand_back_streams and in_offboard and patience

    def _review_waiting(self, obs: failsafes.Observation) -> None:
        if self.opt.silence_s is not None and obs.attitude_age_wall_s > self.opt.silence_s:
            self.end(Exit(ExitStatus.NOT_FLOWN, f"the vehicle went silent for {self.opt.silence_s:g} s while "
                                                "flightctl waited for the pilot"))
            return
        hb = self.tm.heartbeat
        readiness = vehicle_readiness(self.tm.armed, self.tm.airborne if self.tm.landed_state_known else None)
        decision = self.pilot.update(hb.mode if hb is not None else "", readiness)
        self.waiting_stream, self.waiting_idle = decision.stream, decision.idle
        if decision.note:
            self.say(decision.note)
        if decision.engage and self.exit is None:
            p = self.tm.position
            self.engaged = True
            self._take_control((p.x_m, p.y_m))
            self._enter(S.MISSION)
            self.say(f"OFFBOARD (the pilot's): flying {self.targets.describe()}")

    # -- the flight ---------------------------------------------------------------------------
    async def fly(self) -> None:
        try:
            await self._connect()
            if self.opt.engage == "pilot":
                self._advance(S.WAITING)
                await self._until(lambda: self.state is not S.WAITING or self.exit is not None)
            else:
                self._check_auto()
                if self.opt.takeoff_alt_m is not None:
                    await self._arm_and_take_off()
                await self._enter_offboard()
            await self._until(lambda: self.state not in (S.MISSION, S.FAILSAFE_LEVEL))
        except CommandRefused as exc:  # (when the flight already ended, the first reason stays)
            self.end(Exit(ExitStatus.STOPPED_BY_SIGNAL) if self.stop.is_set() else Exit(ExitStatus.NOT_FLOWN, str(exc)))
        await self.finish()

    async def _until(self, done: Callable[[], bool]) -> None:
        """Wait while the ticks decide (:meth:`review`); a signal ends the flight even if no tick comes."""
        while not done():
            if self.stop.is_set():
                self.end(Exit(ExitStatus.STOPPED_BY_SIGNAL))
                await self.flight_clock.pause()
                continue
            await self.flight_clock.until(lambda: done() or self.stop.is_set())

    async def _connect(self) -> None:
        await self.offboard.wait_for(lambda: self.tm.heartbeat is not None, self.opt.connect_timeout_s,
                                     self.setup.no_vehicle_text, self.halt)
        hb = self.tm.heartbeat
        self.say(f"vehicle {hb.system_id}: autopilot {hb.autopilot}, type {hb.vehicle_type}, mode {hb.mode}, "
                 f"{'armed' if hb.armed else 'disarmed'}")
        await self.setup.connected(self.offboard, self.halt)

    def _check_auto(self) -> None:
        """``--engage auto`` takes OFFBOARD only with a take-off or on an armed, airborne vehicle."""
        tm = self.tm
        readiness = vehicle_readiness(tm.armed, tm.airborne if tm.landed_state_known else None)
        refusal = auto_refusal(readiness, self.opt.takeoff_alt_m is not None, tm.heartbeat.mode)
        if refusal is not None:
            raise CommandRefused(refusal)

    async def _arm_and_take_off(self) -> None:
        self._advance(S.ARMING)
        alt = self.opt.takeoff_alt_m
        self.offboard.send(codec.param_set(self.offboard.target(), "MIS_TAKEOFF_ALT", alt))
        self.took_off = True
        await self.offboard.arm(self.opt.arm_timeout_s)
        self._advance(S.TAKEOFF)
        mode_before = self.offboard.mode()
        await self.offboard.take_off(self.opt.arm_timeout_s)
        # PX4's take-off altitude is over home; right after boot the estimator's z origin can sit
        # off the ground (seen: 0.8 m), so accept the height over where we armed as well
        z_armed = self.tm.position.z_m if self.tm.position is not None else 0.0
        taken_over = TakeoffWatch(mode_before, self.flight_clock.now())

        def climbed() -> bool:
            z = self.tm.position.z_m
            return max(-z, z_armed - z) > 0.9 * alt

        def taken() -> str | None:
            return taken_over.reason(self.offboard.mode(), self.tm.heartbeat.armed, self.flight_clock.now())

        def over() -> bool:
            return (climbed() and self.offboard.mode() == "AUTO.LOITER") or taken() is not None

        await self.offboard.wait_for(over, 60.0, lambda: f"takeoff to {alt:g} m (at {-self.tm.position.z_m:.1f} m, "
                                                         f"mode {self.offboard.mode()})", self.halt)
        reason = taken()
        if reason is not None:  # the autopilot (a failsafe) or a pilot has the vehicle now: leave it to them
            raise CommandRefused(f"{reason} at {-self.tm.position.z_m:.1f} m: not taking OFFBOARD")

    async def _enter_offboard(self) -> None:
        self._advance(S.PRIMING)
        # the mode flightctl takes over from; if it changes meanwhile (a failsafe, the pilot), the
        # vehicle is someone else's and flightctl must not switch it to OFFBOARD behind their back
        mode_before = self.offboard.mode()

        def changed() -> bool:
            return self.offboard.mode() != mode_before or not self.tm.heartbeat.armed

        # PX4 refuses OFFBOARD unless setpoints already stream; stream for prime_s first
        t0 = self.now()
        await self.offboard.wait_for(lambda: changed() or (self.sent.sent > 0 and self.now() - t0 >= self.opt.prime_s),
                                     30.0, "setpoints to stream", self.halt)
        # like a pilot, take over a settled hover: the autopilot's hold may still be braking
        # after take-off (or fighting a gust); give it up to settle_timeout_s
        settled_since, t_end = None, self.now() + self.opt.settle_timeout_s
        while self.now() < t_end and not self.halt.is_set() and not changed():
            p = self.tm.position
            calm = p is not None and math.hypot(p.vn_mps, p.ve_mps) < self.opt.settle_speed_mps
            settled_since = (settled_since if settled_since is not None else self.now()) if calm else None
            if settled_since is not None and self.now() - settled_since >= 1.0:
                break
            await self.flight_clock.pause()
        if changed():
            state = self.offboard.mode() if self.tm.heartbeat.armed else "disarmed"
            raise CommandRefused(f"the vehicle went from {mode_before} to {state} before flightctl took over: "
                                 "not taking OFFBOARD")
        p = self.tm.position
        problem = self.leash.altitude_problem(-p.z_m)
        if problem is not None:
            raise CommandRefused(f"not taking OFFBOARD: {problem}")
        self.engaged = True  # from the request on: whatever the answer, a hand-back follows
        self.engage_point_ne_m = (p.x_m, p.y_m)
        self._advance(S.ENTER_OFFBOARD)
        if not await self.offboard.set_mode("OFFBOARD", self.opt.offboard_timeout_s, trust_ack=True):
            reason = self.tm.statustext[-1] if self.tm.statustext else "no reason given"
            raise CommandRefused(f"the vehicle did not enter OFFBOARD ({reason})")
        p = self.tm.position
        self._take_control((p.x_m, p.y_m))
        self._advance(S.MISSION)
        self.say(f"OFFBOARD: flying {self.targets.describe()}")

    def _lands(self, action: str) -> bool:
        """Whether the hand-back lands: in auto as asked (and on a signal); a pilot's flight only on a
        land command, never on a signal or a mission's end (the pilot lands it)."""
        if self.opt.engage == "pilot":
            return action == "land-now" and not self.stop.is_set()
        return action == "land-now" or (action == "land" and self.opt.land_at_end) or self.stop.is_set()

    async def finish(self) -> None:
        """Hand control back: hold, then land if asked; never fight a pilot who took over, and
        never touch a vehicle flightctl did not take."""
        if self.state is S.DONE:
            return
        if self.exit is None:
            self.end(Exit(ExitStatus.STOPPED_BY_SIGNAL if self.stop.is_set() else ExitStatus.NOT_FLOWN))
        if not (self.engaged or self.took_off):
            self._enter(S.DONE)
            return
        self._enter(S.HANDING_BACK)
        action = self.exit.status.action
        armed = self.tm.heartbeat is not None and self.tm.heartbeat.armed
        if action != "release" and armed:
            if self.offboard.mode() in ("OFFBOARD", ""):
                # the heartbeat, not the acknowledgement, says when the level stream may stop
                await self.offboard.set_mode("AUTO.LOITER", max(3.0, self.opt.handback_stream_s))
            if self._lands(action):
                self._enter(S.LANDING)
                if await self.offboard.set_mode("AUTO.LAND", 3.0):
                    await self._wait_landed()
        self._enter(S.DONE)

    async def _wait_landed(self) -> None:
        t_end = self.flight_clock.now() + self.opt.land_timeout_s
        while self.flight_clock.now() < t_end:
            hb = self.tm.heartbeat
            if (hb and not hb.armed) or self.tm.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND:
                return
            if self.offboard.mode() not in ("AUTO.LAND", "AUTO.LOITER"):
                return  # someone else is flying it now
            await self.flight_clock.pause()
