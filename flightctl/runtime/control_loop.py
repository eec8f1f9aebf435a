"""One control tick: telemetry and target in, a setpoint out (or none), a record row.

No zombie setpoints: the only code that sends a setpoint is :meth:`ControlLoop.tick`, right
after it computed it. If the loop stalls, nothing goes out and the autopilot's own
offboard-loss failsafe (COM_OF_LOSS_T) takes over; a setpoint older than ``stall_s`` when it
would leave is dropped, not sent.

What it sends depends on the flight state, which only the supervisor changes: before the
take-over the attitude the vehicle already has (so the switch to OFFBOARD changes nothing for
it), in the mission the control law's output, in the failsafe wings level, after the hand-back
nothing. In the mission every tick goes past the failsafe monitors.
"""

from __future__ import annotations

import math
from typing import Callable

from flightctl.mavlink import codec
from flightctl.runtime import failsafes
from flightctl.runtime.flight_control import FlightControl, TickInput, TickOutput
from flightctl.runtime.pacing import Tick
from flightctl.runtime.record import FlightRecord, tick_row
from flightctl.runtime.supervisor import State
from flightctl.runtime.velocity import VelocitySelector


class ControlLoop:
    def __init__(self, opt, tm, supervisor, targets, send: Callable[[object], bool], mode: Callable[[], str],
                 target_system: Callable[[], int], record: FlightRecord, now: Callable[[], float],
                 wall: Callable[[], float], overruns: Callable[[], int] = lambda: 0,
                 skipped: Callable[[], int] = lambda: 0,
                 say: Callable[[str], None] = lambda text: None):
        self.opt = opt
        self.tm = tm
        self.sup = supervisor
        self.targets = targets
        self.send = send
        self.mode = mode
        self.target_system = target_system
        self.record = record
        self.now = now
        self.wall = wall
        self.overruns = overruns
        self.skipped = skipped
        self.fc: FlightControl | None = None  # once the vehicle is known (the supervisor's setup)
        self.before = [failsafes.StaleTelemetry(opt.stale_s, opt.stale_wall, opt.clock != "wall"), failsafes.ModeTaken(),
                       failsafes.PositionLost(opt.rtk_loss_limit_s, opt.velocity_loss_limit_s)]
        self.selector = VelocitySelector(opt.velocity_source, opt.rtk_bridge_s, say=say)
        self.velocity = None
        # with PX4's own velocity loop flying, our attitude output and tilt limit say nothing about the vehicle
        self.after = [] if opt.velocity_command else [
            failsafes.TiltSaturated(opt.tilt_saturated_s),
            failsafes.EstimateDiverging(opt.divergence_mps, opt.divergence_s),
            failsafes.VehicleSaturated()]
        self.stats = {"sent": 0, "dropped_stale_setpoints": 0, "stale_events": 0}
        self.last_output: TickOutput | None = None
        self.last_input: TickInput | None = None
        self.requested_controller: str | None = None  # a switch of control law, taken at the next mission tick
        self._held_attitude: tuple[float, float] | None = None
        self._last_tick_wall: float | None = None

    # -- inputs -----------------------------------------------------------------------------
    def _tick_input(self, state: State, wall_now: float) -> TickInput | None:
        tm = self.tm
        if tm.attitude is None or tm.position is None:
            return None
        v = self.velocity = self.selector.select(tm, self.now(), wall_now, self.opt.clock != "wall")
        a, p = tm.attitude, tm.position
        tvn = tve = 0.0
        if state is State.MISSION:
            tvn, tve = self.targets.target(self.now(), (p.x_m, p.y_m))
        return TickInput(a.roll_rad, a.pitch_rad, a.yaw_rad, v.vn_mps, v.ve_mps, p.vd_mps, p.z_m, v.fresh, tvn, tve,
                         v.vertical_valid)

    def _observation(self, wall_now: float, out: TickOutput | None = None) -> failsafes.Observation:
        tm, v = self.tm, self.velocity
        return failsafes.Observation(
            attitude_age_wall_s=wall_now - tm.attitude_wall_s,
            attitude_age_vehicle_s=tm.vehicle_time_s - tm.attitude.time_boot_s,
            rtk_age_s=v.rtk_age_s, velocity_age_s=v.velocity_age_s,
            mode=self.mode(), tilt_limited=bool(out and out.tilt_limited),
            attitude_error_rad=self._attitude_error(),
            thrust_saturated=bool(out and out.thrust_norm >= self.opt.limits.thrust_max - 1e-9),
            v_fwd_mps=out.v_fwd_mps if out else 0.0, v_right_mps=out.v_right_mps if out else 0.0,
            v_est_fwd_mps=out.est_fwd[2] if out else 0.0, v_est_right_mps=out.est_right[2] if out else 0.0)

    def _attitude_error(self) -> float:
        """How far the vehicle's tilt is from the one we asked for on the previous tick (rad)."""
        sp, a = self.last_output, self.tm.attitude
        if sp is None or a is None or self.sup.state is not State.MISSION:
            return 0.0
        return math.hypot(a.roll_rad - sp.roll_sp_rad, a.pitch_rad - sp.pitch_sp_rad)

    # -- the tick -----------------------------------------------------------------------------
    def tick(self, t: Tick) -> None:
        inp = self._tick_input(self.sup.state, t.wall_s)
        out, sent, latency = None, False, None
        if inp is not None and self.fc is not None:
            out = self._compute(inp, t.wall_s)
            if out is not None and self.sup.streaming:
                sent, latency = self._send(inp, out, t)
        self.last_output, self.last_input = out, inp
        if inp is not None:  # nothing to record before the first attitude and position
            period = t.wall_s - self._last_tick_wall if self._last_tick_wall is not None else None
            self._last_tick_wall = t.wall_s
            self.record.write(tick_row(self.now(), t.wall_s, t.deadline_s, self.tm, self.mode(), self.sup.state.value,
                                       sent, self.overruns(), inp, out, latency, period, self.velocity.source,
                                       self.skipped()),
                              t.wall_s)

    def _compute(self, inp: TickInput, wall_now: float) -> TickOutput | None:
        fc, sup, now = self.fc, self.sup, self.now()
        if sup.state is State.MISSION:
            ended = failsafes.check(self.before, now, self._observation(wall_now))
            if ended is not None:
                self.stats["stale_events"] += int(ended.status.action == "level")  # stale or lost: both level
                sup.end(ended)
        state = sup.state
        if state is State.MISSION:
            if self.requested_controller is not None:
                fc = self.fc = fc.switched(self.requested_controller, inp)
                self.requested_controller = None
            out = fc.tick(inp)
            ended = failsafes.check(self.after, now, self._observation(wall_now, out))
            if ended is not None:
                sup.end(ended)  # the setpoint just computed is not sent: we are handing back
            return out
        if state is State.FAILSAFE_LEVEL:
            return fc.level_hold(inp)
        if state is State.ENTER_OFFBOARD:
            # the switch may take effect any tick now: keep asking for the attitude the vehicle had
            # when we asked for it (following the measured attitude would decay it)
            if self._held_attitude is None:
                self._held_attitude = (inp.roll_rad, inp.pitch_rad)
            fc.engage(inp)
            return fc.hold_attitude(inp, *self._held_attitude)
        if sup.streaming:
            fc.engage(inp)  # follow the vehicle until we take over
            if self.tm.autopilot_thrust is not None and self.opt.hover_thrust is None and self.mode() == "AUTO.LOITER":
                # while the autopilot holds, its collective is the hover thrust (PX4's estimate)
                fc.set_hover_thrust(0.9 * fc.hover_thrust_initial + 0.1 * self.tm.autopilot_thrust)
            return fc.hold_attitude(inp, inp.roll_rad, inp.pitch_rad)
        return None

    def _send(self, inp: TickInput, out: TickOutput, t: Tick) -> tuple[bool, float | None]:
        if self.wall() - t.wall_s > self.opt.stall_s:
            self.stats["dropped_stale_setpoints"] += 1  # never send a setpoint from the past
            return False, None
        ms = round(self.tm.vehicle_time_s * 1000)  # the batch stamp exactly (int() truncates 4.18 s to 4179)
        if self.opt.velocity_command and self.sup.state is State.MISSION:
            msg = codec.velocity_target(ms, self.target_system(), inp.target_vn_mps, inp.target_ve_mps, 0.0,
                                        self.fc.yaw_hold_rad, z_m=self.fc.z_hold_m)
        else:
            msg = codec.attitude_target(ms, self.target_system(), out.roll_sp_rad, out.pitch_sp_rad, out.yaw_sp_rad,
                                        out.thrust_norm)
        self.send(msg)
        self.stats["sent"] += 1
        arrival = t.trigger_wall_s if self.opt.clock != "wall" else self.tm.attitude_wall_s
        return True, self.wall() - arrival
