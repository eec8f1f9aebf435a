"""The vertical loop of one 50 Hz tick: altitude hold to a collective thrust. Pure, no I/O.

Two laws behind the gains file's ``[vertical] controller``: :class:`AltitudePi` (altitude P, a
climb-rate PI; the default) and :class:`AltitudeRmIsmc` (altitude P around RM-ISMC on the climb
rate, :mod:`flightctl.design.vertical`). Both scale the collective by the hover thrust and
divide it by the setpoint's ``cos(roll) cos(pitch)`` (a tilted vehicle needs more to hold height).
Up is positive here (``v_up = -vd``); the altitude hold keeps NED ``z_hold_m``.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

from flightctl.control.fast import RmIsmcAxisTick

G_MPS2 = 9.80665


@dataclass(frozen=True)
class VerticalGains:
    """Altitude P -> climb-rate PI -> collective thrust, scaled by the hover thrust.

    Softer than PX4's MPC_Z_VEL_P_ACC 4 / I 2 because RTK velocity arrives ~0.2 s late here,
    while PX4 closes its loop on the EKF's unlagged estimate.
    """

    kp_z: float = 0.8
    kp_vz: float = 2.0
    ki_vz: float = 0.6


@dataclass
class VerticalState:
    """What the record shows of the vertical law's last tick (NaN where the law has none)."""

    target_vu_mps: float = 0.0  # the altitude P's climb-rate target
    ref_vu_mps: float = math.nan  # RM-ISMC's reference-model climb rate
    sigma: float = math.nan  # RM-ISMC's sliding variable
    u: float = 0.0  # the collective sent, relative to the hover thrust (T / T_hover - 1)


class AltitudeHold:
    """Altitude P (and I): the climb rate (up, m/s) back to ``z_hold_m`` (NED), within ``max_climb_mps``.

    The integral (``ki_z``, 1/s^2; 0: a P alone) is for a climb rate that disagrees with the altitude:
    PX4's EKF reports a vertical velocity whose integral drifts from its own altitude (3.5 m over the
    72 s compare profile on SIH, up to 0.3 m/s at 5 m/s), and a P alone leaves bias / kp_z of altitude
    error. Its share of the target is bounded to half the climb limit (anti-windup)."""

    def __init__(self, kp_z: float, ki_z: float, max_climb_mps: float, dt_s: float):
        self.kp_z, self.ki_z, self.max_climb_mps, self.dt_s = kp_z, ki_z, max_climb_mps, dt_s
        self.integral_mps = 0.0

    def reset(self) -> None:
        self.integral_mps = 0.0

    def target(self, z_hold_m: float, z_m: float) -> float:
        err_up = z_m - z_hold_m
        if self.ki_z > 0.0:
            bound = 0.5 * self.max_climb_mps
            self.integral_mps = min(max(self.integral_mps + self.ki_z * err_up * self.dt_s, -bound), bound)
        v = self.kp_z * err_up + self.integral_mps
        return min(max(v, -self.max_climb_mps), self.max_climb_mps)


class ClimbRate:
    """The climb rate the loop closes on (up, m/s): the reported one, less its drift from the
    altitude's own derivative, learnt over ``blend_s`` (0: the reported one as it is).

    A complementary filter: the reported climb rate above ``1 / (2 pi blend_s)``, the altitude's
    derivative below. PX4's EKF reports a vertical velocity whose integral departs from its own
    altitude (3.5 m over the 72 s compare profile on SIH, up to 0.3 m/s at 5 m/s; PX4 publishes
    ``z_deriv`` beside ``vz`` for this); a loop on the climb rate alone holds the wrong altitude.
    Not reset when a law engages: it describes the sensor, not the law."""

    def __init__(self, blend_s: float, dt_s: float):
        self.dt_s = dt_s
        self.alpha = dt_s / blend_s if blend_s > 0.0 else 0.0
        self.drift_mps = 0.0
        self._z_prev: float | None = None

    def update(self, z_m: float, vd_mps: float, valid: bool) -> float:
        v_up = -vd_mps
        if not valid:
            self._z_prev = None
            return v_up + self.drift_mps
        if self.alpha > 0.0 and self._z_prev is not None:
            dz_up = (self._z_prev - z_m) / self.dt_s
            self.drift_mps += self.alpha * (dz_up - v_up - self.drift_mps)
        self._z_prev = z_m
        return v_up + self.drift_mps


class AltitudePi:
    """Altitude P -> climb-rate PI (conditional integration) -> collective."""

    def __init__(self, gains: VerticalGains, limits, dt_s: float, hover_thrust: float, hold: AltitudeHold,
                 climb: ClimbRate):
        self.gains, self.limits, self.dt_s, self.hold, self.climb = gains, limits, dt_s, hold, climb
        self.hover_thrust_initial = hover_thrust
        self._integral = 0.0
        self.state = VerticalState()

    @property
    def hover_thrust(self) -> float:
        """The initial guess corrected by the climb-rate integrator: in steady hover the integral
        is exactly what the guess missed (a payload raises it until the altitude holds again)."""
        return self.hover_thrust_initial * (1.0 + self.gains.ki_vz * self._integral / G_MPS2)

    def engage(self, vd_mps: float) -> None:
        self._integral = 0.0
        self.hold.reset()

    def thrust(self, z_hold_m: float, z_m: float, vd_mps: float, valid: bool, fresh: bool, tilt_cos: float) -> float:
        lim, g, dt = self.limits, self.gains, self.dt_s
        v_up = self.climb.update(z_m, vd_mps, valid)
        if valid:
            self.state.target_vu_mps = self.hold.target(z_hold_m, z_m)
            err_up = self.state.target_vu_mps - v_up
        else:
            err_up = 0.0  # no altitude while RTK is out: hold the learnt collective (the integral)
        accel_up = g.kp_vz * err_up + g.ki_vz * self._integral
        thrust = self.hover_thrust_initial * (1.0 + accel_up / G_MPS2) / tilt_cos
        clipped = min(max(thrust, lim.thrust_min), lim.thrust_max)
        if clipped == thrust or (thrust > clipped) != (err_up > 0):  # conditional integration
            self._integral += err_up * dt
        self.state.u = clipped * tilt_cos / self.hover_thrust_initial - 1.0
        return clipped


class AltitudeRmIsmc:
    """Altitude P -> RM-ISMC on the climb rate (the vertical design) -> collective.

    The filter is told the collective actually sent (after the thrust limits) and updates on the
    climb rate alone (the realised collective is not measured). While the altitude is not valid
    (an RTK outage) the last collective is held, as the PI holds its integral."""

    def __init__(self, design, limits, hover_thrust: float, hold: AltitudeHold, climb: ClimbRate):
        self.design, self.limits, self.hold, self.climb = design, limits, hold, climb
        self.hover_thrust_initial = hover_thrust
        self._axis = RmIsmcAxisTick(design)
        self.state = VerticalState()

    @property
    def hover_thrust(self) -> float:
        """The collective the filter estimates the vehicle flies: the hover thrust in a steady hover."""
        return self.hover_thrust_initial * (1.0 + self._axis.x_post[0])

    def engage(self, vd_mps: float) -> None:
        v_up = -vd_mps + self.climb.drift_mps
        self._axis.start([0.0, 0.0, v_up, v_up], v_up, 0.0)
        self.hold.reset()
        self.state = VerticalState(ref_vu_mps=v_up, sigma=0.0)

    def thrust(self, z_hold_m: float, z_m: float, vd_mps: float, valid: bool, fresh: bool, tilt_cos: float) -> float:
        lim, ax, st = self.limits, self._axis, self.state
        v_up = self.climb.update(z_m, vd_mps, valid)
        target = self.hold.target(z_hold_m, z_m) if valid else 0.0
        # the collective's own measurement is its prediction: a nil innovation (it is not measured)
        u = ax.tick(ax.x[0], v_up if valid else 0.0, target, v_valid=valid and fresh, predict=False)
        if not valid:
            u = st.u
        thrust = self.hover_thrust_initial * (1.0 + u) / tilt_cos
        clipped = min(max(thrust, lim.thrust_min), lim.thrust_max)
        st.u = clipped * tilt_cos / self.hover_thrust_initial - 1.0
        ax.predict(st.u)
        st.target_vu_mps, st.ref_vu_mps, st.sigma = target, ax.v_ref_mps, ax.sigma
        return clipped


class HoverThrustLearner:
    """The hover thrust from the autopilot's own collective while the autopilot flies the vehicle
    (before flightctl takes over): ``T_hover = T cos(roll) cos(pitch)``, filtered over ``tau_s``,
    while the flight is steady over the last ``window_s``: the climb rate's mean change below
    ``max_accel_mps2`` (the collective is then within ``max_accel / g``, 3 %, of the hover thrust),
    the collective within ``max_thrust_change`` of its mean there (the autopilot's command leads the
    acceleration it makes: a climb that starts to slow is seen at once), the climb below
    ``max_climb_mps`` (where drag is small).

    A steady climb teaches it as a hover does: a collective that climbs without accelerating is
    holding the weight. A pilot who selects OFFBOARD while PX4 still climbs after its take-off then
    hands over a learnt collective (gated on the climb rate alone, the estimate stayed at PX4's
    MPC_THR_HOVER 0.5 against the 0.34 flown, and the climb ran on 0.42 m). Pure: no I/O, no clock
    (``t_s`` is the caller's)."""

    def __init__(self, tau_s: float = 0.2, window_s: float = 0.5, max_accel_mps2: float = 0.3,
                 max_thrust_change: float = 0.06, max_climb_mps: float = 3.0):
        self.tau_s, self.window_s = tau_s, window_s
        self.max_accel_mps2, self.max_thrust_change, self.max_climb_mps = max_accel_mps2, max_thrust_change, max_climb_mps
        self._window: collections.deque[tuple[float, float, float]] = collections.deque()  # (t_s, v_up, T cos)
        self._t_last: float | None = None

    def reset(self) -> None:
        """Forget the history (the autopilot stopped flying the vehicle, or it landed)."""
        self._window.clear()
        self._t_last = None

    def update(self, t_s: float, hover_thrust: float, thrust: float | None, vd_mps: float, tilt_cos: float) -> float:
        """The estimate after this tick, from ``hover_thrust`` before it (unchanged unless steady)."""
        window = self._window
        dt = t_s - self._t_last if self._t_last is not None else 0.0
        self._t_last = t_s
        if thrust is None or dt > self.window_s:
            window.clear()  # no collective heard, or a gap in the ticks: nothing is steady across it
            if thrust is None:
                return hover_thrust
        level = thrust * tilt_cos
        window.append((t_s, -vd_mps, level))
        while len(window) > 1 and t_s - window[1][0] >= self.window_s:
            window.popleft()
        span = t_s - window[0][0]
        if span < self.window_s or abs(vd_mps) > self.max_climb_mps:
            return hover_thrust
        a_up = (window[-1][1] - window[0][1]) / span
        mean = sum(w[2] for w in window) / len(window)
        if abs(a_up) > self.max_accel_mps2 or abs(level - mean) > self.max_thrust_change * mean:
            return hover_thrust
        return hover_thrust + min(1.0, dt / self.tau_s) * (level - hover_thrust)


def make_vertical_loop(vertical_design, params, pi_gains: VerticalGains, limits, dt_s: float, hover_thrust: float):
    """RM-ISMC when there is a vertical design, else the PI; either with the altitude hold ``kp_z, ki_z``
    and the climb rate blended over ``climb_blend_s`` (``params``: the gains file's ``[vertical]``;
    None: the PI's ``kp_z`` alone, the climb rate as reported)."""
    kp_z, ki_z, blend_s = ((params.kp_z, params.ki_z, params.climb_blend_s) if params is not None
                           else (pi_gains.kp_z, 0.0, 0.0))
    hold, climb = AltitudeHold(kp_z, ki_z, limits.max_climb_mps, dt_s), ClimbRate(blend_s, dt_s)
    if vertical_design is not None:
        return AltitudeRmIsmc(vertical_design, limits, hover_thrust, hold, climb)
    return AltitudePi(pi_gains, limits, dt_s, hover_thrust, hold, climb)
