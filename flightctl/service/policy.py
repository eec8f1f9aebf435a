"""What a well-formed command may ask of this flight: rate, envelope, leash and flight state.

The checks, in the checker's order (after authentication and before the schema):

1. rate (:class:`TokenBucket`): at most ``rate_per_s`` commands a second, bursts of ``burst``;

then, on the parsed :class:`~flightctl.service.schema.Command`:

2. envelope (:func:`check_envelope`), category ``envelope``: for a velocity, its speed against
   the gains file's ``max_speed_mps``, the steady tilt that speed needs against drag against the
   tilt limit, then its reach (held ``hold_s`` from where the vehicle is now, then stopped at the
   tilt limit) against the leash's ``max_distance_m``; for a mission, the same speed and tilt
   checks on every segment's speed (a velocity segment's ``|v|``, a sine's amplitude, a position
   segment's ``max_speed_mps``), then the mission's reach from where the vehicle is now;
3. state (:func:`check_state`), category ``state``: only ``abort`` before the vehicle is ours;
   a control-law switch only while hovering.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

from flightctl.gains import EnvelopeParams
from flightctl.leash import Leash, mission_reach_m, velocity_reach_m
from flightctl.mission import Mission
from flightctl.service.refusal import _Refused, fmt, fmt_pair, show
from flightctl.service.schema import Command


def _gains_default_leash() -> Leash:
    """The leash a gains file gets when its ``[envelope]`` names none: a hand-built Envelope is
    never unleashed by omission."""
    defaults = {f.name: f.default for f in dataclasses.fields(EnvelopeParams)}
    lo_m, hi_m = defaults["altitude_band_m"]
    return Leash(float(defaults["max_distance_m"]), (float(lo_m), float(hi_m)))


DEFAULT_LEASH = _gains_default_leash()


def _steady_tilt_rad(model_params: Any, mass_kg: float, k_att: float, speed_mps: float) -> float:
    """Tilt (rad) that holds ``speed_mps`` against drag at ``mass_kg`` (the design's attitude
    target times K_att). Module-level so the Envelope stays printable and comparable."""
    from flightctl.design import steady_attitude_target_rad  # scipy: only when gains are used

    return steady_attitude_target_rad(model_params, speed_mps, mass_kg) * k_att


@dataclass(frozen=True)
class Envelope:
    """What a live command may ask for: the gains file's top speed, a tilt limit, and the leash."""

    max_speed_mps: float
    max_tilt_rad: float
    steady_tilt_rad: Callable[[float], float]  # horizontal speed (m/s) -> steady tilt it needs (rad)
    leash: Leash = DEFAULT_LEASH

    @classmethod
    def from_gains(cls, gains: Any, max_tilt_rad: float) -> "Envelope":
        """The envelope of a gains file; the steady tilt at the lightest mass of
        ``[envelope] mass_range_kg`` (drag tilts a light vehicle most: the worst case, docs/mqtt.md)."""
        lightest_kg = min(gains.envelope.mass_range_kg)
        tilt = partial(_steady_tilt_rad, gains.model, lightest_kg, gains.model.k_att)
        return cls(float(gains.envelope.max_speed_mps), float(max_tilt_rad), tilt, Leash.from_gains(gains))

    def speed_problem(self, speed_mps: float, what: str) -> str | None:
        """Why ``speed_mps`` is above the top speed (None when it is not)."""
        if speed_mps <= self.max_speed_mps:
            return None
        got, limit = fmt_pair(speed_mps, self.max_speed_mps)
        return f"{what} {got} m/s is above the envelope's max_speed_mps {limit}"

    def tilt_problem(self, speed_mps: float, what: str) -> str | None:
        """Why holding ``speed_mps`` would need more tilt than allowed (None when it would not)."""
        tilt_rad = float(self.steady_tilt_rad(speed_mps))
        if tilt_rad <= self.max_tilt_rad:  # NaN fails this too
            return None
        got, limit = fmt_pair(tilt_rad, self.max_tilt_rad)
        return (f"{what} {fmt(speed_mps)} m/s needs a steady tilt of {got} rad against drag, "
                f"above the tilt limit {limit} rad")


@dataclass(frozen=True)
class FlightView:
    """What the checker needs to know of the flight right now (the caller decides ``hovering``).

    ``offset_ne_m``: north, east (m) from where flightctl took control; None before the take-over,
    when a command would start from the engage point itself.
    """

    state: str
    hovering: bool
    controller: str
    offset_ne_m: tuple[float, float] | None = None

    @property
    def start_ne_m(self) -> tuple[float, float]:
        """Where a command's path starts, relative to the engage point (m)."""
        if self.offset_ne_m is None:
            return (0.0, 0.0)
        north_m, east_m = self.offset_ne_m
        return (float(north_m), float(east_m))


class TokenBucket:
    """``rate_per_s`` tokens a second, at most ``burst`` saved up; time from the caller."""

    def __init__(self, rate_per_s: float, burst: int):
        self.rate_per_s, self.burst = rate_per_s, burst
        self.tokens = float(burst)
        self.last_s: float | None = None

    def take(self, now_mono_s: float) -> bool:
        if self.last_s is not None and now_mono_s > self.last_s:  # a clock going back adds nothing
            self.tokens = min(float(self.burst), self.tokens + (now_mono_s - self.last_s) * self.rate_per_s)
        if self.last_s is None or now_mono_s > self.last_s:
            self.last_s = now_mono_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


def _segment_speeds(mission: Mission) -> list[tuple[int, str, float]]:
    """(segment number, field, speed m/s) for every speed a mission can ask for.

    Velocity and sine segments as specified; a position segment's ``max_speed_mps`` too, since
    its outer loop may command up to that speed.
    """
    out = []
    for i, seg in enumerate(mission.segments, start=1):
        if seg.kind == "velocity":
            out.append((i, "velocity_ned_mps", math.hypot(*seg.velocity_ned_mps)))
        elif seg.kind == "sine":
            out.append((i, "amplitude_mps", abs(seg.amplitude_mps)))
        elif seg.kind == "position":
            out.append((i, "max_speed_mps", seg.max_speed_mps))
    return out


def _speed_and_tilt(envelope: Envelope, speed_mps: float, what: str) -> None:
    problem = envelope.speed_problem(speed_mps, what) or envelope.tilt_problem(speed_mps, what)
    if problem:
        raise _Refused("envelope", problem)


def check_envelope(cmd: Command, envelope: Envelope, start_ne_m: tuple[float, float] = (0.0, 0.0)) -> None:
    """Speed, steady tilt and leash for a velocity or a mission (every segment), from ``start_ne_m``."""
    if cmd.command == "velocity":
        speed_mps = math.hypot(cmd.vn_mps, cmd.ve_mps)
        _speed_and_tilt(envelope, speed_mps, "velocity: speed")
        reach_m = velocity_reach_m(start_ne_m, cmd.vn_mps, cmd.ve_mps, cmd.hold_s, envelope.max_tilt_rad)
        what = (f"velocity: {fmt(cmd.vn_mps)}, {fmt(cmd.ve_mps)} m/s for {fmt(cmd.hold_s)} s "
                f"(from {fmt(math.hypot(*start_ne_m))} m out)")
        problem = envelope.leash.distance_problem(reach_m, what)
    elif cmd.command == "mission" and cmd.mission is not None:
        name = show(cmd.mission.name)
        for i, seg in enumerate(cmd.mission.segments, start=1):
            if seg.kind == "attitude":  # open-loop tilt: a tune's mission file, not a remote command
                raise _Refused("envelope", f"mission {name}: segment {i} kind \"attitude\" (open loop) is not "
                                           "taken over MQTT; fly it from a mission file")
        for i, field, speed_mps in _segment_speeds(cmd.mission):
            _speed_and_tilt(envelope, speed_mps, f"mission {name}: segment {i} {field}")
        reach_m = mission_reach_m(cmd.mission, envelope.max_tilt_rad, start_ne_m=start_ne_m)
        what = f"mission {name} (from {fmt(math.hypot(*start_ne_m))} m out)"
        problem = envelope.leash.distance_problem(reach_m, what)
    else:
        return
    if problem:
        raise _Refused("envelope", problem)


def check_state(cmd: Command, flight: FlightView) -> None:
    """Only abort before the vehicle is ours; a control-law switch only while hovering."""
    if cmd.command == "abort":
        if flight.state == "done":
            raise _Refused("state", "abort: the flight is already done")
        return
    if flight.state != "mission":
        raise _Refused("state", f"{cmd.command}: the flight is in state {show(flight.state)}, not \"mission\" "
                                "(only abort is taken before the vehicle is ours)")
    if cmd.command == "controller" and not flight.hovering:
        raise _Refused("state", "controller: switching the control law only while hovering")
