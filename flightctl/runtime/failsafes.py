"""Failsafe monitors: one small pure object per rule, ``update(now_s, obs) -> Exit | None``.

Like PX4's Commander checks: each reads one :class:`Observation` of the tick (what the vehicle
said, what the controller did, how old the data is) and says whether the flight must end, how
(:class:`~flightctl.exits.ExitStatus`) and why. They hold only their own timers; the supervisor
alone acts on what they return. Tested with a stepped clock, no SITL (tests/runtime/test_failsafes_units.py).
"""

from __future__ import annotations

from dataclasses import dataclass

from flightctl.exits import Exit, ExitStatus


@dataclass(frozen=True)
class Observation:
    """One tick as the monitors see it (times in s; ``*_age_wall_s`` since arrival, monotonic)."""

    attitude_age_wall_s: float
    attitude_age_vehicle_s: float  # vehicle time since the newest attitude
    mode: str
    rtk_age_s: float = 0.0  # since the newest RTK (LOCAL_POSITION_NED) sample, mission time
    velocity_age_s: float = 0.0  # since the newest velocity sample of any source used
    tilt_limited: bool = False
    v_fwd_mps: float = 0.0  # measured, heading frame
    v_right_mps: float = 0.0
    v_est_fwd_mps: float = 0.0  # the filter's estimate
    v_est_right_mps: float = 0.0
    attitude_error_rad: float = 0.0  # |measured tilt - the tilt we asked for a tick ago| (vector)
    thrust_saturated: bool = False  # the altitude loop asks for its maximum collective
    distance_from_engage_m: float = 0.0  # horizontal, from where flightctl took control
    altitude_m: float | None = None  # above the local origin (-z); None: unknown


class StaleTelemetry:
    """The attitude stream too old: since it arrived (a silent link stops the vehicle's clock too),
    and, when we pace on the vehicle's clock, by its own timestamps. A fast failsafe: without the
    attitude nothing can be controlled (a lost position is :class:`PositionLost`'s, and slower)."""

    def __init__(self, stale_s: float, stale_wall_s: float, vehicle_clock: bool):
        self.stale_s = stale_s
        self.stale_wall_s = stale_wall_s
        self.vehicle_clock = vehicle_clock

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        silent = obs.attitude_age_wall_s > self.stale_wall_s
        old = self.vehicle_clock and obs.attitude_age_vehicle_s > self.stale_s
        return Exit(ExitStatus.STALE_TELEMETRY) if silent or old else None


class PositionLost:
    """RTK lost for longer than ``rtk_limit_s`` (bridged on GPS and prediction until then), or no
    velocity from any source for longer than ``velocity_limit_s``."""

    def __init__(self, rtk_limit_s: float, velocity_limit_s: float):
        self.rtk_limit_s = rtk_limit_s
        self.velocity_limit_s = velocity_limit_s

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        if obs.rtk_age_s > self.rtk_limit_s:
            return Exit(ExitStatus.POSITION_LOST, f"RTK position lost for more than {self.rtk_limit_s:g} s: "
                                                  "levelled, then handed back to the autopilot's hold")
        if obs.velocity_age_s > self.velocity_limit_s:
            return Exit(ExitStatus.POSITION_LOST, f"no velocity (RTK or GPS) for more than {self.velocity_limit_s:g} s: "
                                                  "levelled, then handed back to the autopilot's hold")
        return None


class ModeTaken:
    """The pilot or a ground station switched out of OFFBOARD: stop commanding at once."""

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        if obs.mode != "OFFBOARD":
            return Exit(ExitStatus.TAKEN_OVER, f"mode taken away ({obs.mode or 'no heartbeat'}): stopped commanding")
        return None


class _Persistent:
    """A condition that must hold for longer than ``limit_s`` (mission time) before it counts."""

    def __init__(self, limit_s: float):
        self.limit_s = limit_s
        self.since_s: float | None = None

    def held_too_long(self, now_s: float, condition: bool) -> bool:
        if not condition:
            self.since_s = None
            return False
        if self.since_s is None:
            self.since_s = now_s
        return now_s - self.since_s > self.limit_s


class TiltSaturated(_Persistent):
    """The tilt limit clips the command for too long: the target is out of reach (or the vehicle
    cannot follow); hand back rather than lean at the limit."""

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        if self.held_too_long(now_s, obs.tilt_limited):
            return Exit(ExitStatus.TILT_SATURATED, f"tilt saturated for more than {self.limit_s:g} s")
        return None


class EstimateDiverging(_Persistent):
    """The filter's velocity and the measured one disagree by more than ``threshold_mps`` for too long."""

    def __init__(self, threshold_mps: float, limit_s: float):
        super().__init__(limit_s)
        self.threshold_mps = threshold_mps

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        apart = max(abs(obs.v_est_fwd_mps - obs.v_fwd_mps), abs(obs.v_est_right_mps - obs.v_right_mps))
        if self.held_too_long(now_s, apart > self.threshold_mps):
            return Exit(ExitStatus.DIVERGING)
        return None


class VehicleSaturated:
    """The vehicle cannot do what it is asked: its attitude stays away from the setpoint (a motor
    out, an arm broken, a payload it cannot lift), or the collective sits at its maximum. Hand back
    before it tilts further: the autopilot's own hold has its own failure handling."""

    def __init__(self, attitude_error_rad: float = 0.3, attitude_s: float = 1.0, thrust_s: float = 1.5):
        self.attitude_error_rad = attitude_error_rad
        self.attitude = _Persistent(attitude_s)
        self.thrust = _Persistent(thrust_s)

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        off = self.attitude.held_too_long(now_s, obs.attitude_error_rad > self.attitude_error_rad)
        full = self.thrust.held_too_long(now_s, obs.thrust_saturated)
        if off:
            return Exit(ExitStatus.VEHICLE_SATURATED, f"attitude more than {self.attitude_error_rad:g} rad off its "
                                                      f"setpoint for more than {self.attitude.limit_s:g} s")
        if full:
            return Exit(ExitStatus.VEHICLE_SATURATED, f"collective thrust at its maximum for more than "
                                                      f"{self.thrust.limit_s:g} s")
        return None


class LeashBroken:
    """Wind or a fault carried the vehicle beyond the leash (distance from the engage point, or
    outside the altitude band): hand back to the autopilot's hold. Commands and missions that
    would leave it are refused before they fly (flightctl/leash.py); this catches the rest."""

    def __init__(self, leash):
        self.leash = leash

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        problem = None
        if obs.distance_from_engage_m > self.leash.max_distance_m:
            problem = (f"{obs.distance_from_engage_m:.1f} m from where flightctl took control, beyond the "
                       f"envelope's max_distance_m {self.leash.max_distance_m:g}")
        elif obs.altitude_m is not None:
            problem = self.leash.altitude_problem(obs.altitude_m)
        return Exit(ExitStatus.LEASH, problem) if problem else None


def check(monitors, now_s: float, obs: Observation) -> Exit | None:
    """The first monitor that ends the flight (every monitor sees every tick: timers stay right)."""
    first = None
    for m in monitors:
        result = m.update(now_s, obs)
        if first is None:
            first = result
    return first
