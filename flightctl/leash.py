"""The leash: how far from where flightctl took control, and in what altitude band, it may fly.

Pure: numbers in, a one-line problem (or None) out. The gains file's ``[envelope]`` sets it
(``max_distance_m``, ``altitude_band_m``); three users share it:

* a mission (a file, or one sent over MQTT) is refused when its targets would carry the vehicle
  beyond ``max_distance_m`` (:func:`mission_reach_m`: the path its velocity targets integrate to,
  plus the distance to stop from its top speed at the tilt limit);
* a live velocity command the same way (:func:`velocity_reach_m`);
* in flight, :class:`~flightctl.runtime.failsafes.LeashBroken` hands back to the autopilot's hold
  when wind or a fault carries the vehicle out anyway.

Distances are horizontal, from the engage point (north, east in the vehicle's local frame);
altitude is above the local origin (``-z`` of LOCAL_POSITION_NED: PX4 puts it at home).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

G_MPS2 = 9.80665
_ATTITUDE_STOP_TILT_RAD = 0.2  # after an open-loop segment the velocity law stops the vehicle at least this hard


@dataclass(frozen=True)
class Leash:
    max_distance_m: float
    altitude_band_m: tuple[float, float]

    @classmethod
    def from_gains(cls, gains) -> "Leash":
        env = gains.envelope
        return cls(float(env.max_distance_m), (float(env.altitude_band_m[0]), float(env.altitude_band_m[1])))

    def distance_problem(self, distance_m: float, what: str) -> str | None:
        """Why ``distance_m`` from the engage point is beyond the leash (None when it is not)."""
        if distance_m <= self.max_distance_m:  # NaN fails this too
            return None
        return (f"{what} would take the vehicle {distance_m:.4g} m from where flightctl took control, "
                f"beyond the envelope's max_distance_m {self.max_distance_m:g}")

    def altitude_problem(self, altitude_m: float) -> str | None:
        """Why ``altitude_m`` (above the local origin) is outside the band (None when it is not)."""
        lo, hi = self.altitude_band_m
        if lo <= altitude_m <= hi:
            return None
        side = "below" if altitude_m < lo else "above"
        return f"altitude {altitude_m:.2f} m is {side} the envelope's altitude_band_m [{lo:g}, {hi:g}]"


def stopping_distance_m(speed_mps: float, max_tilt_rad: float) -> float:
    """Distance to brake from ``speed_mps`` at the tilt limit: ``v^2 / (2 g tan(tilt))`` (m)."""
    return speed_mps * speed_mps / (2.0 * G_MPS2 * math.tan(max(max_tilt_rad, 1e-3)))


def _norm(p: tuple[float, float]) -> float:
    return math.hypot(p[0], p[1])


def _position_segment_end(p0, target, kp_per_s: float, vmax_mps: float, duration_s: float) -> tuple[float, float]:
    """Where PX4's outer P loop (``v = kp (p_sp - p)``, at most ``vmax``) leaves the vehicle: it
    moves on the straight line to the target, at ``vmax`` while far, then exponentially."""
    ex, ey = target[0] - p0[0], target[1] - p0[1]
    e0 = math.hypot(ex, ey)
    if e0 == 0.0:
        return target
    knee = vmax_mps / kp_per_s  # error below which the loop no longer saturates
    t_sat = max(0.0, (e0 - knee) / vmax_mps)
    if duration_s <= t_sat:
        e = e0 - vmax_mps * duration_s
    else:
        e = min(e0, knee) * math.exp(-kp_per_s * (duration_s - t_sat))
    return target[0] - ex * e / e0, target[1] - ey * e / e0


def mission_path_extremes(mission, start_ne_m: tuple[float, float] = (0.0, 0.0)) -> list[tuple[float, float]]:
    """The points of a mission's target path (integrated velocity, from ``start_ne_m``) where the
    distance from the origin can peak: each segment moves on a straight line, so its ends (and a
    sine's turning point) are enough. Position segments hold points relative to the start."""
    p = (float(start_ne_m[0]), float(start_ne_m[1]))
    origin = p
    points = [p]
    drift_m = drift_mps = 0.0  # a run of open-loop attitude segments: how far and fast it can carry the vehicle
    for seg in mission.segments:
        if seg.kind == "attitude":
            # the heading is not known here: the worst direction, every tilt adding to the speed
            accel = G_MPS2 * math.tan(math.hypot(*seg.tilt_rad))
            drift_m += drift_mps * seg.duration_s + 0.5 * accel * seg.duration_s ** 2
            drift_mps += accel * seg.duration_s
            n = _norm(p)
            points.append((n + drift_m + stopping_distance_m(drift_mps, _ATTITUDE_STOP_TILT_RAD), 0.0))
            continue
        drift_m = drift_mps = 0.0
        if seg.kind == "velocity":
            p = (p[0] + seg.velocity_ned_mps[0] * seg.duration_s, p[1] + seg.velocity_ned_mps[1] * seg.duration_s)
            points.append(p)
        elif seg.kind == "sine":
            # v = A sin(2 pi t / P): displacement A P / (2 pi) (1 - cos(2 pi t / P)), largest at t = P / 2
            scale = seg.amplitude_mps * seg.period_s / (2.0 * math.pi)
            d_max = scale * (1.0 - math.cos(2.0 * math.pi * min(seg.duration_s, seg.period_s / 2) / seg.period_s))
            d_end = scale * (1.0 - math.cos(2.0 * math.pi * seg.duration_s / seg.period_s))
            e = (1.0, 0.0) if seg.axis == "north" else (0.0, 1.0)
            points.append((p[0] + d_max * e[0], p[1] + d_max * e[1]))
            p = (p[0] + d_end * e[0], p[1] + d_end * e[1])
            points.append(p)
        elif seg.kind == "position":
            target = (origin[0] + seg.position_ned_m[0], origin[1] + seg.position_ned_m[1])
            points.append(target)
            p = _position_segment_end(p, target, seg.kp_per_s, seg.max_speed_mps, seg.duration_s)
            points.append(p)
    return points


def mission_top_speed_mps(mission) -> float:
    """The fastest target a mission can ask for (m/s)."""
    speeds = [0.0]
    for seg in mission.segments:
        if seg.kind == "velocity":
            speeds.append(_norm(seg.velocity_ned_mps))
        elif seg.kind == "sine":
            speeds.append(abs(seg.amplitude_mps))
        elif seg.kind == "position":
            speeds.append(seg.max_speed_mps)
    drift = 0.0
    for seg in mission.segments:  # a run of attitude segments, each adding to the speed (worst case)
        drift = drift + G_MPS2 * math.tan(math.hypot(*seg.tilt_rad)) * seg.duration_s if seg.kind == "attitude" else 0.0
        speeds.append(drift)
    return max(speeds)


def mission_reach_m(mission, max_tilt_rad: float, start_ne_m: tuple[float, float] = (0.0, 0.0)) -> float:
    """How far from the engage point a mission started at ``start_ne_m`` can take the vehicle (m):
    the farthest point of its target path plus the distance to stop from its top speed."""
    far = max(_norm(p) for p in mission_path_extremes(mission, start_ne_m))
    return far + stopping_distance_m(mission_top_speed_mps(mission), max_tilt_rad)


def velocity_reach_m(start_ne_m: tuple[float, float], vn_mps: float, ve_mps: float, hold_s: float,
                     max_tilt_rad: float) -> float:
    """How far a velocity held for ``hold_s`` from ``start_ne_m`` takes the vehicle, then stopped (m)."""
    end = (start_ne_m[0] + vn_mps * hold_s, start_ne_m[1] + ve_mps * hold_s)
    return max(_norm(start_ne_m), _norm(end)) + stopping_distance_m(math.hypot(vn_mps, ve_mps), max_tilt_rad)


def mission_problem(mission, leash: Leash, max_tilt_rad: float,
                    start_ne_m: tuple[float, float] = (0.0, 0.0)) -> str | None:
    """Why a mission would leave the leash (None when it stays inside)."""
    return leash.distance_problem(mission_reach_m(mission, max_tilt_rad, start_ne_m), f"mission {mission.name!r}")
