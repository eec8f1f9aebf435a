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
    position_age_wall_s: float
    data_age_vehicle_s: float  # vehicle time since the older of the newest attitude and position
    mode: str
    tilt_limited: bool = False
    v_fwd_mps: float = 0.0  # measured, heading frame
    v_right_mps: float = 0.0
    v_est_fwd_mps: float = 0.0  # the filter's estimate
    v_est_right_mps: float = 0.0


class StaleTelemetry:
    """Attitude or position too old: since it arrived (a silent link stops the vehicle's clock too),
    and, when we pace on the vehicle's clock, by its own timestamps."""

    def __init__(self, stale_s: float, stale_wall_s: float, vehicle_clock: bool):
        self.stale_s = stale_s
        self.stale_wall_s = stale_wall_s
        self.vehicle_clock = vehicle_clock

    def update(self, now_s: float, obs: Observation) -> Exit | None:
        silent = max(obs.attitude_age_wall_s, obs.position_age_wall_s) > self.stale_wall_s
        old = self.vehicle_clock and obs.data_age_vehicle_s > self.stale_s
        return Exit(ExitStatus.STALE_TELEMETRY) if silent or old else None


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


def check(monitors, now_s: float, obs: Observation) -> Exit | None:
    """The first monitor that ends the flight (every monitor sees every tick: timers stay right)."""
    first = None
    for m in monitors:
        result = m.update(now_s, obs)
        if first is None:
            first = result
    return first
