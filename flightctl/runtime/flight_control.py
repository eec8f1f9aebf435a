"""One 50 Hz tick of the whole vehicle: horizontal RM-ISMC (or a baseline), yaw hold and a
vertical loop (:mod:`flightctl.runtime.vertical`), to a roll/pitch/yaw/thrust setpoint. Pure:
floats in, floats out, no I/O.

Frames: the horizontal velocity is rotated from NED into the heading frame (forward, right).
Forward velocity is driven by pitch (nose down, negative pitch, accelerates forward: the
axis' attitude is ``theta = -pitch``); right velocity by roll (``theta = roll``).
"""

from __future__ import annotations

import math
from collections import deque
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from flightctl.control.base import make_controller
from flightctl.control.fast import RmIsmcAxisTick
from flightctl.gains import VerticalParams
from flightctl.runtime.vertical import VerticalGains, VerticalState, make_vertical_loop


@dataclass(frozen=True)
class Limits:
    """Output limits: tilt (rad, on the combined roll/pitch), tilt rate (rad/s), thrust range."""

    max_tilt_rad: float = 0.5
    max_tilt_rate_rad_s: float = 4.0
    thrust_min: float = 0.08
    thrust_max: float = 0.95
    max_climb_mps: float = 1.5


class AxisLoop:
    """Kalman update + controller + predict for one horizontal axis, for any controller kind.

    RM-ISMC runs on the scalar hot path; the baselines on the reference implementation
    (they are comparisons, not what flies at 50 Hz on a small computer).
    """

    def __init__(self, design, kind: str):
        self.kind = kind
        if kind == "rmismc":
            self._fast = RmIsmcAxisTick(design)
        else:
            from flightctl.control.kalman import SteadyStateKalman  # filterpy: only the baselines need it

            self._fast = None
            self._kf = SteadyStateKalman.from_design(design)
            self._kf.reset()
            self._ctl = make_controller(kind, design)
            self._h_theta = design.kalman_m[:, 0].copy()
        self.sigma = 0.0
        self.u_eq_rad = math.nan  # the sliding-mode laws' equivalent control (NaN for PID)
        self.v_ref_mps = 0.0
        self.estimate = (0.0, 0.0, 0.0, 0.0)

    def reset(self, theta_rad: float = 0.0, v_mps: float = 0.0, k_att: float = 1.0, x0=None,
              u_now: float | None = None) -> None:
        """Start at the current state: the estimate (``x0``, else the measured attitude and
        velocity), the reference model at the vehicle's velocity, and the integral so that the
        first command is ``u_now`` (else the one that keeps the attitude the autopilot was
        holding): bumpless transfer, no jolt when taking over in wind or changing the law."""
        x0 = [float(v) for v in x0] if x0 is not None else [theta_rad, 0.0, v_mps, v_mps]
        u_now = theta_rad / k_att if u_now is None else u_now
        if self._fast:
            self._fast.start(x0, v_mps, u_now)  # the reference starts where the vehicle is
        else:
            self._kf.reset(np.array(x0), u_now)  # with a dead time: the commands in flight held u_now
            self._ctl.reset()
            if hasattr(self._ctl, "reference"):
                self._ctl.reference.reset(np.array([0.0, 0.0, v_mps]))
            if hasattr(self._ctl, "hold_output"):
                self._ctl.hold_output(u_now, np.array(x0))

    def tick(self, theta_rad: float, v_meas_mps: float, v_valid: bool, target_mps: float) -> float:
        if self._fast:
            u = self._fast.tick(theta_rad, v_meas_mps, target_mps, v_valid=v_valid, predict=False)
            self.sigma, self.v_ref_mps, self.u_eq_rad = self._fast.sigma, self._fast.v_ref_mps, self._fast.u_eq_rad
            self.estimate = tuple(self._fast.x_post)
            return u
        if v_valid:
            x = self._kf.update(np.array([theta_rad, v_meas_mps]))
        else:  # attitude only: innovation on theta with the theta column of M
            x = self._kf.x + self._h_theta * (theta_rad - self._kf.x[0])
            self._kf.set_estimate(x)  # (reset would also clear the commands in flight)
        cmd = self._ctl.step(x, target_mps, v_meas_mps if v_valid else None)
        self.sigma, self.v_ref_mps, self.estimate, self.u_eq_rad = cmd.sigma, cmd.v_ref_mps, tuple(x), cmd.u_eq_rad
        return cmd.u_rad

    def prior(self) -> list[float]:
        """The filter's prediction for the next tick, [theta, a, v, v_d]."""
        return [float(v) for v in (self._fast.x if self._fast else self._kf.x)]

    def innovation(self, v_meas_mps: float) -> float:
        """The measured velocity minus the filter's prediction of it (before this tick's update)."""
        return v_meas_mps - self.prior()[3]

    def predict(self, u_sent_rad: float) -> None:
        if self._fast:
            self._fast.predict(u_sent_rad)
        else:
            self._kf.predict(u_sent_rad)


@dataclass
class TickInput:
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    vn_mps: float
    ve_mps: float
    vd_mps: float
    z_m: float  # NED down
    velocity_fresh: bool  # a new velocity sample arrived since the last tick
    target_vn_mps: float
    target_ve_mps: float
    vertical_valid: bool = True  # z and vd are current (not during an RTK dropout: hold the collective)


@dataclass
class TickOutput:
    """The setpoint and everything the record and the failsafe monitors need to know of the tick
    (nothing outside reads the control law's internals)."""

    roll_sp_rad: float
    pitch_sp_rad: float
    yaw_sp_rad: float
    thrust_norm: float
    v_fwd_mps: float  # measured velocity, heading frame
    v_right_mps: float
    target_fwd_mps: float
    target_right_mps: float
    u_fwd_rad: float  # the laws' outputs before the tilt limits
    u_right_rad: float
    tilt_limited: bool
    est_fwd: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # Kalman estimate [theta, a, v, v_d]
    est_right: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    ref_fwd_v_mps: float = 0.0  # reference-model velocity
    ref_right_v_mps: float = 0.0
    sigma_fwd: float = 0.0  # sliding variable
    sigma_right: float = 0.0
    hover_thrust: float = 0.0  # the altitude loop's hover-thrust estimate
    velocity_gated: bool = False  # a velocity sample arrived but the innovation gate refused it (a jump)
    u_eq_fwd_rad: float = math.nan  # equivalent control of the sliding-mode laws (NaN for PID)
    u_eq_right_rad: float = math.nan
    vertical: VerticalState = field(default_factory=VerticalState)  # the vertical law's climb-rate target, reference, sigma, collective


def velocity_gate_mps(design, sigmas: float = 6.0, floor_mps: float = 1.0) -> float:
    """How far a velocity sample may fall from the filter's prediction before it counts as a jump:
    ``sigmas`` standard deviations of the steady-state innovation of v_d (``H P H^T + R``), and
    never below ``floor_mps`` (a model that misses drag or wind leaves innovations of a few 0.1 m/s)."""
    d, p = design.discrete, design.kalman_p
    s = d.h @ p @ d.h.T + np.diag(design.gains.kalman.r)
    return max(floor_mps, sigmas * math.sqrt(float(s[1, 1])))


class FlightControl:
    """Both horizontal axes, yaw hold, altitude hold: one call per 50 Hz tick."""

    def __init__(self, design, kind: str = "rmismc", limits: Limits = Limits(),
                 vertical: VerticalGains = VerticalGains(), hover_thrust: float = 0.5):
        """``vertical``: the altitude PI's gains; with a vertical design (``design.vertical``, the gains
        file's ``[vertical] controller = "rmismc"``) RM-ISMC flies the vertical axis instead."""
        self.design = design
        self.kind = kind
        self.dt_s = design.dt_s
        self.limits = limits
        self.vertical = vertical
        self.forward = AxisLoop(design, kind)
        self.right = AxisLoop(design, kind)
        self.altitude = make_vertical_loop(design.vertical, design.gains.vertical, vertical, limits, self.dt_s,
                                           hover_thrust)
        self._tilt_lead, lag_ticks = self.tilt_lead(design.gains)
        self._sent_attitude: deque[tuple[float, float]] = deque([(0.0, 0.0)], maxlen=lag_ticks + 1)
        self.yaw_hold_rad = 0.0
        self.z_hold_m = 0.0
        self._last_roll_sp = 0.0
        self._last_pitch_sp = 0.0
        self.gate_mps = velocity_gate_mps(design)
        self.gated_samples = 0

    @staticmethod
    def tilt_lead(gains) -> tuple[float, int]:
        """How far the attitude moves toward its setpoint while the collective acts, ``1 - exp(-t_thrust
        / T_att)`` (the first-order attitude loop of eq. 3 over the collective's lag and dead time:
        ``[vertical] t_thrust_s + t_delay_s``, the defaults without the section; an identification
        determines their sum far better than the split), and the attitude's dead time in ticks."""
        vp = gains.vertical or VerticalParams()
        t_thrust = vp.t_thrust_s + vp.t_delay_s
        m = gains.model
        return 1.0 - math.exp(-t_thrust / m.t_att_s), int(round(m.t_delay_s * gains.loop_rate_hz))

    @property
    def hover_thrust(self) -> float:
        """The vertical loop's hover-thrust estimate (a payload raises it until the altitude holds)."""
        return self.altitude.hover_thrust

    @property
    def hover_thrust_initial(self) -> float:
        return self.altitude.hover_thrust_initial

    def set_hover_thrust(self, hover_thrust: float) -> None:
        """New initial guess (e.g. the autopilot's own hover thrust seen while it holds)."""
        self.altitude.hover_thrust_initial = min(max(hover_thrust, 0.05), 0.95)

    def engage(self, inp: TickInput) -> None:
        """Take over at the current state: hold this yaw and altitude, start the filters here."""
        c, s = math.cos(inp.yaw_rad), math.sin(inp.yaw_rad)
        v_fwd = c * inp.vn_mps + s * inp.ve_mps
        v_right = -s * inp.vn_mps + c * inp.ve_mps
        k_att = self.design.gains.model.k_att
        self.forward.reset(-inp.pitch_rad, v_fwd, k_att)
        self.right.reset(inp.roll_rad, v_right, k_att)
        self.yaw_hold_rad = inp.yaw_rad
        self.z_hold_m = inp.z_m
        self.altitude.engage(inp.vd_mps)
        self._last_roll_sp, self._last_pitch_sp = inp.roll_rad, inp.pitch_rad

    def switched(self, kind: str, inp: TickInput) -> "FlightControl":
        """The same vehicle loop with another control law, taking over bumplessly: the same yaw and
        altitude hold and hover thrust, the filter's estimate carried over, the new law's integral
        preloaded to continue the command last sent, and the tilt-rate limit from that command. The
        vertical loop is not the horizontal law's: it carries on as it was."""
        fc = FlightControl(self.design, kind, self.limits, self.vertical, self.hover_thrust)
        fc.altitude = self.altitude
        self._carry_sent_attitude(fc)
        c, s = math.cos(self.yaw_hold_rad), math.sin(self.yaw_hold_rad)
        v_fwd, v_right = c * inp.vn_mps + s * inp.ve_mps, -s * inp.vn_mps + c * inp.ve_mps
        k_att = fc.design.gains.model.k_att
        tilt_fwd, tilt_right = self.tilt_held_frame(inp)
        fc.forward.reset(tilt_fwd, v_fwd, k_att, x0=self.forward.prior(), u_now=-self._last_pitch_sp)
        fc.right.reset(tilt_right, v_right, k_att, x0=self.right.prior(), u_now=self._last_roll_sp)
        fc.yaw_hold_rad, fc.z_hold_m = self.yaw_hold_rad, self.z_hold_m
        fc._last_roll_sp, fc._last_pitch_sp = self._last_roll_sp, self._last_pitch_sp
        return fc

    def with_design(self, design) -> "FlightControl":
        """The same law on another design of the same vehicle (the link's delay carried in:
        :func:`flightctl.design.with_link_delay`), every state carried over: RM-ISMC's estimate,
        reference, integral and commands in flight (:meth:`RmIsmcAxisTick.carry_from`), the holds, the
        vertical loop. Only RM-ISMC has a predictor to change; the other laws keep their design."""
        if self.kind != "rmismc":
            return self
        fc = FlightControl(design, self.kind, self.limits, self.vertical, self.hover_thrust)
        fc.forward._fast.carry_from(self.forward._fast)
        fc.right._fast.carry_from(self.right._fast)
        for a, b in ((fc.forward, self.forward), (fc.right, self.right)):
            a.sigma, a.u_eq_rad, a.v_ref_mps, a.estimate = b.sigma, b.u_eq_rad, b.v_ref_mps, b.estimate
        fc.altitude, fc.yaw_hold_rad, fc.z_hold_m = self.altitude, self.yaw_hold_rad, self.z_hold_m
        fc._last_roll_sp, fc._last_pitch_sp, fc.gated_samples = self._last_roll_sp, self._last_pitch_sp, self.gated_samples
        self._carry_sent_attitude(fc)
        return fc

    def _carry_sent_attitude(self, fc: "FlightControl") -> None:
        """``fc`` continues the setpoints sent so far (a longer dead time: the oldest held further back)."""
        sent, n = list(self._sent_attitude), fc._sent_attitude.maxlen
        fc._sent_attitude = deque([sent[0]] * max(0, n - len(sent)) + sent, maxlen=n)

    def tilt_held_frame(self, inp: TickInput) -> tuple[float, float]:
        """The measured tilt ``(theta_fwd, theta_right) = (-pitch, roll)`` in the held heading's frame,
        the frame of the velocities and of the setpoints. Roll and pitch are measured about the
        vehicle's actual heading, and the autopilot tilts the thrust where the setpoint's heading
        says (it aligns the thrust first, the heading after): with the heading off by ``d`` (a weak
        motor's yaw torque, a gust) the measured angles are the held frame's rotated by ``d``."""
        d = math.remainder(inp.yaw_rad - self.yaw_hold_rad, math.tau)
        f, r = -inp.pitch_rad, inp.roll_rad
        if d == 0.0:
            return f, r
        c, s = math.cos(d), math.sin(d)
        return c * f - s * r, s * f + c * r

    def hold_attitude(self, inp: TickInput, roll_rad: float, pitch_rad: float) -> TickOutput:
        """Before we take over: ask for the attitude the vehicle already has, so that whenever
        the autopilot switches to OFFBOARD nothing changes for the vehicle (e.g. it keeps
        leaning into the wind); the altitude loop runs as usual."""
        thrust = self._thrust(inp, roll_rad, pitch_rad)
        return self._output(roll_rad, pitch_rad, thrust, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False)

    def open_loop(self, inp: TickInput, fwd_rad: float, right_rad: float) -> TickOutput:
        """An attitude segment of a mission (identification doublets): this tilt of the held
        heading, within the tilt and tilt-rate limits, the altitude loop as usual. The law is
        restarted on every such tick at the vehicle's state and the command just sent, so that
        when the segment ends it takes over from there without a jolt."""
        roll, pitch, limited = self._limit_attitude(right_rad, -fwd_rad)
        thrust = self._thrust(inp, roll, pitch)
        c, s = math.cos(self.yaw_hold_rad), math.sin(self.yaw_hold_rad)
        v_fwd, v_right = c * inp.vn_mps + s * inp.ve_mps, -s * inp.vn_mps + c * inp.ve_mps
        k_att = self.design.gains.model.k_att
        tilt_fwd, tilt_right = self.tilt_held_frame(inp)
        self.forward.reset(tilt_fwd, v_fwd, k_att, u_now=-pitch)
        self.right.reset(tilt_right, v_right, k_att, u_now=roll)
        return self._output(roll, pitch, thrust, v_fwd, v_right, 0.0, 0.0, -pitch, roll, limited)

    def level_hold(self, inp: TickInput) -> TickOutput:
        """Failsafe setpoint: wings level (reached within the tilt-rate limit, like any command), held
        yaw, hover thrust with the altitude loop."""
        roll, pitch, limited = self._limit_attitude(0.0, 0.0)
        thrust = self._thrust(inp, roll, pitch)
        return self._output(roll, pitch, thrust, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, limited)

    def idle(self, inp: TickInput) -> TickOutput:
        """A vehicle disarmed or on the ground: level at its heading, zero collective (the motors
        idle if OFFBOARD is selected there; nothing climbs until a pilot takes off)."""
        self.engage(inp)
        self._last_roll_sp = self._last_pitch_sp = 0.0
        return TickOutput(0.0, 0.0, inp.yaw_rad, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False,
                          hover_thrust=self.hover_thrust)

    def tick(self, inp: TickInput) -> TickOutput:
        c, s = math.cos(self.yaw_hold_rad), math.sin(self.yaw_hold_rad)
        v_fwd = c * inp.vn_mps + s * inp.ve_mps
        v_right = -s * inp.vn_mps + c * inp.ve_mps
        r_fwd = c * inp.target_vn_mps + s * inp.target_ve_mps
        r_right = -s * inp.target_vn_mps + c * inp.target_ve_mps
        fresh, gated = inp.velocity_fresh, False
        if fresh and math.hypot(self.forward.innovation(v_fwd), self.right.innovation(v_right)) > self.gate_mps:
            # an RTK jump, not a velocity the vehicle can have reached in one period: predict across it
            fresh, gated = False, True
            self.gated_samples += 1
        tilt_fwd, tilt_right = self.tilt_held_frame(inp)
        u_fwd = self.forward.tick(tilt_fwd, v_fwd, fresh, r_fwd)
        u_right = self.right.tick(tilt_right, v_right, fresh, r_right)
        roll_sp, pitch_sp, limited = self._limit_attitude(u_right, -u_fwd)
        # the filters must see the input the vehicle was actually given
        self.forward.predict(-pitch_sp)
        self.right.predict(roll_sp)
        thrust = self._thrust(inp, roll_sp, pitch_sp)
        return self._output(roll_sp, pitch_sp, thrust, v_fwd, v_right, r_fwd, r_right, u_fwd, u_right, limited, gated)

    def _output(self, roll_sp, pitch_sp, thrust, v_fwd, v_right, r_fwd, r_right, u_fwd, u_right, limited,
                gated=False) -> TickOutput:
        f, r = self.forward, self.right
        return TickOutput(roll_sp, pitch_sp, self.yaw_hold_rad, thrust, v_fwd, v_right, r_fwd, r_right, u_fwd, u_right,
                          limited, f.estimate, r.estimate, f.v_ref_mps, r.v_ref_mps, f.sigma, r.sigma, self.hover_thrust,
                          gated, f.u_eq_rad, r.u_eq_rad, dataclasses.replace(self.altitude.state))

    def _limit_attitude(self, roll: float, pitch: float) -> tuple[float, float, bool]:
        lim = self.limits
        limited = False
        tilt = math.hypot(roll, pitch)
        if tilt > lim.max_tilt_rad:
            scale = lim.max_tilt_rad / tilt
            roll, pitch, limited = roll * scale, pitch * scale, True
        step = lim.max_tilt_rate_rad_s * self.dt_s
        d_roll, d_pitch = roll - self._last_roll_sp, pitch - self._last_pitch_sp
        change = math.hypot(d_roll, d_pitch)
        if change > step:  # limit the tilt vector's rate, whatever its direction
            k = step / change
            roll, pitch, limited = self._last_roll_sp + k * d_roll, self._last_pitch_sp + k * d_pitch, True
        self._last_roll_sp, self._last_pitch_sp = roll, pitch
        return roll, pitch, limited

    def _thrust(self, inp: TickInput, roll_sp: float, pitch_sp: float) -> float:
        """The collective for the vertical loop's acceleration, divided by ``cos(roll) cos(pitch)``
        of the attitude the vehicle will have when that collective acts: the measured attitude moved
        toward the setpoint that acts on it by then (sent a dead time ago) over the collective's lag
        (:meth:`_tilt_lead`). Dividing by the setpoint's tilt instead climbs while the vehicle is
        still tilting up and sinks while it levels: 0.21 m against 0.07 m worst on the SITL's
        tracking mission."""
        self._sent_attitude.append((roll_sp, pitch_sp))
        acting_roll, acting_pitch = self._sent_attitude[0]
        lead = self._tilt_lead
        roll = inp.roll_rad + lead * (acting_roll - inp.roll_rad)
        pitch = inp.pitch_rad + lead * (acting_pitch - inp.pitch_rad)
        tilt_cos = max(0.5, math.cos(roll) * math.cos(pitch))
        return self.altitude.thrust(self.z_hold_m, inp.z_m, inp.vd_mps, inp.vertical_valid, inp.velocity_fresh,
                                    tilt_cos)
