"""One control tick: telemetry and target in, a setpoint out (or none), a record row.

    measurements -> one Observation -> Supervisor.review (decides) -> the state, read once
    -> its policy (POLICIES) -> the setpoint -> sent -> the record row

No zombie setpoints: the only code that sends a setpoint is :meth:`ControlLoop.tick`, right
after it computed it. If the loop stalls, nothing goes out and the autopilot's own
offboard-loss failsafe (COM_OF_LOSS_T) takes over; a setpoint older than ``stall_s`` when it
would leave is dropped, not sent.

What each state streams (:attr:`ControlLoop.policies`): before flightctl has the vehicle, a
setpoint the vehicle can take without a jolt (the attitude its autopilot holds and the hover
thrust; idle on a vehicle disarmed or on the ground; nothing while another program's OFFBOARD
flies it); while taking OFFBOARD the attitude held when it was asked for; in the mission the
control law; in a failsafe and through the hand-back wings level (zero velocity when PX4's own
velocity loop flies), until the heartbeat shows the vehicle out of OFFBOARD; then nothing.
"""

from __future__ import annotations

import math
from typing import Callable

from flightctl.mavlink import codec
from flightctl.mavlink.round_trip import RoundTrip
from flightctl.runtime import failsafes
from flightctl.runtime.design_schedule import DesignSchedule
from flightctl.runtime.flight_control import FlightControl, TickInput, TickOutput
from flightctl.runtime.pacing import Tick
from flightctl.runtime.record import FlightRecord, tick_row
from flightctl.runtime.supervisor import SetpointCount, State, Supervisor
from flightctl.runtime.velocity import VelocitySelector
from flightctl.runtime.vertical import HoverThrustLearner

S = State
AUTOPILOT_TARGET_MAX_AGE_S = 0.3  # an ATTITUDE_TARGET this fresh is what the autopilot holds now
ROUND_TRIP_PERIOD_S = 0.2  # a TIMESYNC request this often (MAVSDK: 1 Hz; 5 Hz sees a congested link within ~1 s)


class ControlLoop:
    def __init__(self, opt, tm, supervisor: Supervisor, targets, fc: FlightControl, send: Callable[[object], bool],
                 mode: Callable[[], str], target_system: Callable[[], int], record: FlightRecord,
                 now: Callable[[], float], wall: Callable[[], float], pacer_stats, sent: SetpointCount,
                 say: Callable[[str], None] = lambda text: None):
        self.opt = opt
        self.tm = tm
        self.sup = supervisor
        self.targets = targets
        self.fc = fc
        self.send = send
        self.mode = mode
        self.target_system = target_system
        self.record = record
        self.now = now
        self.wall = wall
        self.pacer_stats = pacer_stats
        self.sent = sent
        self.say = say
        self.selector = VelocitySelector(opt.velocity_source, opt.rtk_bridge_s, say=say)
        self.round_trip = RoundTrip()
        self.hover_learner = HoverThrustLearner()
        self._round_trip_sent_s = -math.inf
        self.velocity = None
        self.policies: dict[State, Callable[[TickInput], TickOutput | None]] = {
            S.CONNECTING: self._bumpless, S.ARMING: self._bumpless, S.TAKEOFF: self._bumpless,
            S.PRIMING: self._bumpless, S.WAITING: self._waiting, S.ENTER_OFFBOARD: self._entering,
            S.MISSION: self._mission, S.FAILSAFE_LEVEL: self._level, S.HANDING_BACK: self._handing_back,
            S.LANDING: self._silent, S.DONE: self._silent}
        self.last_output: TickOutput | None = None
        self.last_input: TickInput | None = None
        self.sending = False  # the last tick sent a setpoint (a ground station's setpoints are dropped then)
        self._requested_controller: str | None = None
        self._law_output: TickOutput | None = None  # the control law's output on the previous tick
        self._held_attitude: tuple[float, float] | None = None
        self._last_tick_wall: float | None = None
        # RM-ISMC's designs (the flight's, hover, the link's delay): the hover variant is a whole design
        # (~0.15 s), made here, before the flight, never in a tick
        self.schedule = DesignSchedule.for_design(fc.design)

    def request_controller(self, name: str) -> None:
        """Switch the control law at the next mission tick (bumpless: FlightControl.switched)."""
        self._requested_controller = name

    # -- inputs -----------------------------------------------------------------------------
    def _measurements(self, wall_now: float) -> TickInput | None:
        tm = self.tm
        if tm.attitude is None or tm.position is None:
            return None
        v = self.velocity = self.selector.select(tm, self.now(), wall_now, self.opt.clock != "wall")
        a, p = tm.attitude, tm.position
        return TickInput(a.roll_rad, a.pitch_rad, a.yaw_rad, v.vn_mps, v.ve_mps, p.vd_mps, p.z_m, v.fresh, 0.0, 0.0,
                         v.vertical_valid)

    def _observation(self, inp: TickInput, wall_now: float) -> failsafes.Observation:
        """The tick as the supervisor judges it: this tick's measurements, the law's previous output."""
        tm, v, law = self.tm, self.velocity, self._law_output
        p, engaged_at = tm.position, self.sup.engage_point_ne_m
        distance = math.hypot(p.x_m - engaged_at[0], p.y_m - engaged_at[1]) if engaged_at is not None else 0.0
        attitude_error = 0.0 if law is None else math.hypot(inp.roll_rad - law.roll_sp_rad,
                                                             inp.pitch_rad - law.pitch_sp_rad)
        return failsafes.Observation(
            attitude_age_wall_s=wall_now - tm.attitude_wall_s,
            attitude_age_vehicle_s=tm.vehicle_time_s - tm.attitude.time_boot_s,
            rtk_age_s=v.rtk_age_s, velocity_age_s=v.velocity_age_s,
            mode=self.mode(), tilt_limited=bool(law and law.tilt_limited), attitude_error_rad=attitude_error,
            thrust_saturated=bool(law and law.thrust_norm >= self.opt.limits.thrust_max - 1e-9),
            v_fwd_mps=law.v_fwd_mps if law else 0.0, v_right_mps=law.v_right_mps if law else 0.0,
            v_est_fwd_mps=law.est_fwd[2] if law else 0.0, v_est_right_mps=law.est_right[2] if law else 0.0,
            distance_from_engage_m=distance, altitude_m=-inp.z_m if inp.vertical_valid else None)

    # -- the tick -----------------------------------------------------------------------------
    def tick(self, t: Tick) -> None:
        inp = self._measurements(t.wall_s)
        out, sent, latency, state = None, False, None, self.sup.state
        if inp is not None:
            self.sup.review(self.now(), self._observation(inp, t.wall_s))
            state = self.sup.state  # read once: what the tick streams follows from it alone
            out = self.policies[state](inp)
            if out is not None:
                sent, latency = self._send(state, inp, out, t)
        self.sending = sent
        lockstep = self.opt.clock == "lockstep"
        if not sent and lockstep:
            # the batch still wants its answer: simulated time goes on, the flight record with it
            msg = codec.timesync_request(round(self.tm.vehicle_time_s * 1000))
            self.round_trip.stamp(msg.ts1)
            self.send(msg)
        elif self.tm.system_id is not None and self._round_trip_clock() - self._round_trip_sent_s >= ROUND_TRIP_PERIOD_S:
            self._round_trip_sent_s = self._round_trip_clock()
            self.send(self.round_trip.request(self._round_trip_sent_s, lockstep))
        self.last_output, self.last_input = out, inp
        now = self.now()
        if inp is not None:  # nothing to record before the first attitude and position
            period = t.wall_s - self._last_tick_wall if self._last_tick_wall is not None else None
            self._last_tick_wall = t.wall_s
            row = tick_row(now, t.wall_s, t.deadline_s, self.tm, self.mode(), state.value, sent,
                           self.pacer_stats.overruns, inp, out, latency, period, self.velocity.source,
                           self.pacer_stats.skipped_periods, autopilot_flies=self._autopilot_flies(state))
            rtt = self.round_trip.rtt_s
            sch = self.schedule
            row.update(link_rtt_s="" if rtt is None else f"{rtt:.3f}", link_delay_s=f"{sch.link_delay_s:.3f}",
                       hover_filter=int(sch.hovering and state is S.MISSION))
            self.record.write(row, t.wall_s)

    # -- what each state streams ----------------------------------------------------------------
    def _bumpless(self, inp: TickInput) -> TickOutput | None:
        """Before flightctl has the vehicle: the attitude its autopilot holds (its ATTITUDE_TARGET,
        else the measured attitude) and the hover-thrust estimate, so that OFFBOARD, whenever the
        switch comes, changes nothing for the vehicle; nothing while another program's OFFBOARD flies it."""
        self._law_output = None
        hb = self.tm.heartbeat
        if hb is None or hb.mode == "OFFBOARD":
            return None
        self.fc.engage(inp)  # follow the vehicle until flightctl takes over
        self._learn_hover_thrust(inp)
        target = self._autopilot_target()
        if target is not None:
            return self.fc.hold_attitude(inp, target.roll_rad, target.pitch_rad)
        return self.fc.hold_attitude(inp, inp.roll_rad, inp.pitch_rad)

    def _waiting(self, inp: TickInput) -> TickOutput | None:
        """The pilot's engagement: bumpless while airborne, idle on a vehicle disarmed or landed."""
        self._law_output = None
        if not self.sup.waiting_stream:
            return None
        if self.sup.waiting_idle:
            return self.fc.idle(inp)
        hb = self.tm.heartbeat
        if hb is not None and hb.mode == "OFFBOARD":  # (the tick that engages is the mission's)
            return None
        return self._bumpless(inp)

    def _learn_hover_thrust(self, inp: TickInput) -> None:
        """While the autopilot flies a steady hover or climb, its collective is the hover thrust."""
        tm, fc = self.tm, self.fc
        if self.opt.hover_thrust is not None:
            return
        if not tm.airborne:
            self.hover_learner.reset()
            return
        target = self._autopilot_target()
        tilt_cos = math.cos(inp.roll_rad) * math.cos(inp.pitch_rad)
        fc.set_hover_thrust(self.hover_learner.update(self.now(), fc.hover_thrust_initial,
                                                      None if target is None else target.thrust_norm, inp.vd_mps,
                                                      tilt_cos))

    def _autopilot_target(self):
        """The autopilot's ATTITUDE_TARGET if it is what the autopilot holds now (fresh), else None."""
        target = self.tm.autopilot_target
        if target is None or self.wall() - self.tm.autopilot_target_wall_s >= AUTOPILOT_TARGET_MAX_AGE_S:
            return None
        return target

    def _entering(self, inp: TickInput) -> TickOutput:
        """The switch may take effect any tick now: keep asking for the attitude the vehicle had when
        flightctl asked for it (following the measured attitude would decay it)."""
        self._law_output = None
        if self._held_attitude is None:
            self._held_attitude = (inp.roll_rad, inp.pitch_rad)
        self.fc.engage(inp)
        return self.fc.hold_attitude(inp, *self._held_attitude)

    # -- the link's round trip ------------------------------------------------------------------
    def _round_trip_clock(self) -> float:
        """The clock TIMESYNC requests are stamped on: the vehicle's in lockstep, the wall's otherwise."""
        return self.tm.vehicle_time_s if self.opt.clock == "lockstep" else self.wall()

    def on_timesync(self, ts1_ns: int, arrival_s: float) -> None:
        """An answer to a TIMESYNC request (the telemetry reader's hook)."""
        self.round_trip.answered(ts1_ns, self._round_trip_clock())

    def _follow_schedule(self, inp: TickInput) -> None:
        """RM-ISMC's design for this tick (:class:`~flightctl.runtime.design_schedule.DesignSchedule`): the
        link's excess delay carried into the predictor (unless ``--no-follow-link-delay``), the hover
        filter in a hold; swapped bumplessly when it changes. The PID and Method B keep their design."""
        if self.fc.kind != "rmismc":
            return
        sch, was_delay = self.schedule, self.schedule.link_delay_s
        excess = self.round_trip.excess_s if self.opt.follow_link_delay else 0.0
        d = sch.update(self.now(), math.hypot(inp.target_vn_mps, inp.target_ve_mps), excess, self.fc.dt_s)
        if d is None:
            return
        self.fc = self.fc.with_design(d)
        if sch.link_delay_s != was_delay:
            self.say(f"link round trip {self.round_trip.rtt_s:.3f} s ({sch.link_delay_s:.2f} s over its best this "
                     f"flight): flown through with a widened boundary layer, the predictor covering "
                     f"{d.gains.model.t_delay_s:.2f} s of dead time")

    def _mission(self, inp: TickInput) -> TickOutput:
        p = self.tm.position
        inp.target_vn_mps, inp.target_ve_mps = self.targets.target(self.now(), (p.x_m, p.y_m))
        if self._requested_controller is not None:
            self.fc = self.fc.switched(self._requested_controller, inp)
            self._requested_controller = None
        self._follow_schedule(inp)
        tilt = self.targets.attitude(self.now())
        if tilt is not None:  # an open-loop attitude segment: no law output for the monitors to judge
            self._law_output = None
            return self.fc.open_loop(inp, *tilt)
        out = self._law_output = self.fc.tick(inp)
        return out

    def _level(self, inp: TickInput) -> TickOutput:
        self._law_output = None
        return self.fc.level_hold(inp)

    def _handing_back(self, inp: TickInput) -> TickOutput | None:
        """Level until the heartbeat shows the vehicle out of OFFBOARD (the supervisor says how long)."""
        self._law_output = None
        return self.fc.level_hold(inp) if self.sup.hand_back_streams else None

    def _silent(self, inp: TickInput) -> None:
        self._law_output = None
        return None

    def _autopilot_flies(self, state: State) -> bool:
        """The autopilot's own velocity loop has the vehicle (--px4-velocity, once it is ours)."""
        return self.opt.velocity_command and state in (S.MISSION, S.FAILSAFE_LEVEL, S.HANDING_BACK)

    # -- out ----------------------------------------------------------------------------------
    def _send(self, state: State, inp: TickInput, out: TickOutput, t: Tick) -> tuple[bool, float | None]:
        if self.wall() - t.wall_s > self.opt.stall_s:
            self.sent.dropped_stale += 1  # never send a setpoint from the past
            return False, None
        ms = round(self.tm.vehicle_time_s * 1000)  # the batch stamp exactly (int() truncates 4.18 s to 4179)
        if self._autopilot_flies(state):
            # PX4's own velocity loop flies: the mission's target, or zero velocity to level and stop
            vn, ve = (inp.target_vn_mps, inp.target_ve_mps) if state is S.MISSION else (0.0, 0.0)
            msg = codec.velocity_target(ms, self.target_system(), vn, ve, 0.0, self.fc.yaw_hold_rad,
                                        z_m=self.fc.z_hold_m)
        else:
            msg = codec.attitude_target(ms, self.target_system(), out.roll_sp_rad, out.pitch_sp_rad, out.yaw_sp_rad,
                                        out.thrust_norm)
        self.send(msg)
        self.sent.sent += 1
        arrival = t.trigger_wall_s if self.opt.clock != "wall" else self.tm.attitude_wall_s
        return True, self.wall() - arrival
