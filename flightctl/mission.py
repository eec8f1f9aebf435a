"""Missions: timed segments of horizontal velocity targets (NED, m/s), loaded from TOML.

    name = "steps"
    [[segment]]                 # 5 m/s north for 8 s
    kind = "velocity"
    duration_s = 8
    velocity_ned_mps = [5.0, 0.0]
    [[segment]]                 # a sine on east: amplitude 2 m/s, period 10 s
    kind = "sine"
    duration_s = 20
    axis = "east"
    amplitude_mps = 2.0
    period_s = 10.0
    [[segment]]
    kind = "hold"               # zero velocity
    duration_s = 5
    [[segment]]
    kind = "position"           # hold a point (m, NED, relative to where the mission started)
    duration_s = 180            # with an outer P loop on position -> velocity target
    position_ned_m = [0.0, 0.0]
    [[segment]]
    kind = "attitude"           # open loop: this tilt (rad) forward and right of the heading,
    duration_s = 0.8            # flown by flightctl itself (identification doublets; not with
    tilt_rad = [0.1, 0.0]       # --px4-velocity); the velocity law takes over again after it

Loading validates every field and refuses a bad file with a one-line :class:`MissionError`.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass, replace
from pathlib import Path

from flightctl.messages import show_key, show_value
from flightctl.tomlio import read_toml


class MissionError(ValueError):
    """A mission file that cannot be flown (one line, names the segment and field)."""


KINDS = ("velocity", "sine", "hold", "position", "attitude")
MAX_TILT_RAD = 0.6  # an open-loop attitude segment (about 34 deg): beyond it a doublet is no longer small
AXES = ("north", "east")
MAX_SPEED_MPS = 20.0


@dataclass(frozen=True)
class Segment:
    kind: str
    duration_s: float
    velocity_ned_mps: tuple[float, float] = (0.0, 0.0)
    axis: str = "north"
    amplitude_mps: float = 0.0
    period_s: float = 1.0
    position_ned_m: tuple[float, float] = (0.0, 0.0)
    kp_per_s: float = 0.95  # PX4's MPC_XY_P
    max_speed_mps: float = 3.0
    tilt_rad: tuple[float, float] = (0.0, 0.0)  # attitude: (forward, right) tilt of the heading frame (rad)

    def target(self, t_in_segment_s: float, position_ned_m: tuple[float, float] | None = None) -> tuple[float, float]:
        if self.kind == "velocity":
            return self.velocity_ned_mps
        if self.kind == "sine":
            v = self.amplitude_mps * math.sin(2.0 * math.pi * t_in_segment_s / self.period_s)
            return (v, 0.0) if self.axis == "north" else (0.0, v)
        if self.kind == "position" and position_ned_m is not None:
            # outer position loop: v_sp = Kp (p_sp - p), limited in magnitude
            vn = self.kp_per_s * (self.position_ned_m[0] - position_ned_m[0])
            ve = self.kp_per_s * (self.position_ned_m[1] - position_ned_m[1])
            speed = math.hypot(vn, ve)
            if speed > self.max_speed_mps:
                vn, ve = vn * self.max_speed_mps / speed, ve * self.max_speed_mps / speed
            return (vn, ve)
        return (0.0, 0.0)


@dataclass(frozen=True)
class Mission:
    name: str
    segments: tuple[Segment, ...]

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)

    def target(self, t_s: float, position_ned_m: tuple[float, float] | None = None) -> tuple[float, float]:
        """Velocity target (north, east) at ``t_s`` into the mission; zero after the end.

        ``position_ned_m`` is the vehicle's position relative to where the mission started,
        for position segments (without it they ask for zero velocity).
        """
        starts = self._starts()
        i = bisect_right(starts, t_s) - 1
        if i < 0 or t_s >= self.duration_s:
            return (0.0, 0.0)
        return self.segments[i].target(t_s - starts[i], position_ned_m)

    def attitude_target(self, t_s: float) -> tuple[float, float] | None:
        """The (forward, right) tilt an attitude segment flies at ``t_s`` (rad), or None."""
        seg = self._segment_at(t_s)
        return seg.tilt_rad if seg is not None and seg.kind == "attitude" else None

    @property
    def has_attitude(self) -> bool:
        """Some segment is flown open loop in attitude (needs flightctl's own setpoints)."""
        return any(s.kind == "attitude" for s in self.segments)

    def scaled(self, velocity: float = 1.0, tilt: float = 1.0, name: str | None = None) -> "Mission":
        """The same profile with every velocity (target, amplitude, speed limit) times ``velocity``
        and every open-loop tilt times ``tilt`` (both > 0): a packaged excitation sized to a vehicle."""
        for what, f in (("velocity", velocity), ("tilt", tilt)):
            if not (isinstance(f, (int, float)) and math.isfinite(f) and f > 0):
                raise MissionError(f"mission {self.name!r}: {what} scale must be > 0 (got {f!r})")
        segs = tuple(replace(s, velocity_ned_mps=(s.velocity_ned_mps[0] * velocity, s.velocity_ned_mps[1] * velocity),
                             amplitude_mps=s.amplitude_mps * velocity, max_speed_mps=s.max_speed_mps * velocity,
                             tilt_rad=(s.tilt_rad[0] * tilt, s.tilt_rad[1] * tilt)) for s in self.segments)
        return Mission(name or self.name, segs)

    def _segment_at(self, t_s: float) -> Segment | None:
        starts = self._starts()
        i = bisect_right(starts, t_s) - 1
        if i < 0 or t_s >= self.duration_s:
            return None
        return self.segments[i]

    def position_setpoint(self, t_s: float) -> tuple[float, float] | None:
        """The point a position segment holds at ``t_s`` (relative), or None."""
        seg = self._segment_at(t_s)
        return seg.position_ned_m if seg is not None and seg.kind == "position" else None

    def _starts(self) -> list[float]:
        out, t = [], 0.0
        for s in self.segments:
            out.append(t)
            t += s.duration_s
        return out


def constant_velocity(vn_mps: float, ve_mps: float, duration_s: float) -> Mission:
    """``--velocity VN,VE``: hold a velocity for ``duration_s``."""
    return mission_from_dict({"name": "velocity", "segment": [
        {"kind": "velocity", "duration_s": duration_s, "velocity_ned_mps": [vn_mps, ve_mps]}]}, "--velocity")


def _finite(value: int | float) -> bool:
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer beyond any double
        return False


def _num(src: str, where: str, value, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not _finite(value):
        raise MissionError(f"{src}: {where} must be a finite number (got {show_value(value)})")
    if not lo <= value <= hi:
        raise MissionError(f"{src}: {where} must be in [{lo:g}, {hi:g}] (got {value:g})")
    return float(value)


def mission_from_dict(doc: dict, src: str = "<mission>") -> Mission:
    segs = doc.get("segment")
    if not isinstance(segs, list) or not segs:
        raise MissionError(f"{src}: needs at least one [[segment]]")
    name = doc.get("name", Path(src).stem)
    if not isinstance(name, str):
        raise MissionError(f"{src}: name must be a string")
    out = []
    for i, seg in enumerate(segs):
        where = f"segment {i + 1}"
        if not isinstance(seg, dict):
            raise MissionError(f"{src}: {where} must be a table")
        kind = seg.get("kind")
        if kind not in KINDS:
            raise MissionError(f"{src}: {where} kind must be one of {', '.join(KINDS)} (got {show_value(kind)})")
        allowed = {"kind", "duration_s"} | {"velocity": {"velocity_ned_mps"}, "sine": {"axis", "amplitude_mps", "period_s"},
                                            "hold": set(), "attitude": {"tilt_rad"},
                                            "position": {"position_ned_m", "kp_per_s", "max_speed_mps"}}[kind]
        extra = sorted(set(seg) - allowed)
        if extra:
            raise MissionError(f"{src}: {where} field {show_key(extra[0])} is not used by kind {show_value(kind)}")
        if "duration_s" not in seg:
            raise MissionError(f"{src}: {where} duration_s is missing")
        duration = _num(src, f"{where} duration_s", seg["duration_s"], 0.02, 24 * 3600.0)
        if kind == "velocity":
            v = seg.get("velocity_ned_mps")
            if not isinstance(v, list) or len(v) != 2:
                raise MissionError(f"{src}: {where} velocity_ned_mps must be [north, east]")
            vel = tuple(_num(src, f"{where} velocity_ned_mps", x, -MAX_SPEED_MPS, MAX_SPEED_MPS) for x in v)
            out.append(Segment("velocity", duration, vel))
        elif kind == "sine":
            axis = seg.get("axis", "north")
            if axis not in AXES:
                raise MissionError(f"{src}: {where} axis must be north or east (got {show_value(axis)})")
            amp = _num(src, f"{where} amplitude_mps", seg.get("amplitude_mps"), 0.0, MAX_SPEED_MPS)
            period = _num(src, f"{where} period_s", seg.get("period_s"), 0.5, 3600.0)
            out.append(Segment("sine", duration, axis=axis, amplitude_mps=amp, period_s=period))
        elif kind == "position":
            p = seg.get("position_ned_m", [0.0, 0.0])
            if not isinstance(p, list) or len(p) != 2:
                raise MissionError(f"{src}: {where} position_ned_m must be [north, east]")
            pos = tuple(_num(src, f"{where} position_ned_m", x, -10000.0, 10000.0) for x in p)
            kp = _num(src, f"{where} kp_per_s", seg.get("kp_per_s", 0.95), 0.05, 5.0)
            vmax = _num(src, f"{where} max_speed_mps", seg.get("max_speed_mps", 3.0), 0.1, MAX_SPEED_MPS)
            out.append(Segment("position", duration, position_ned_m=pos, kp_per_s=kp, max_speed_mps=vmax))
        elif kind == "attitude":
            tilt = seg.get("tilt_rad")
            if not isinstance(tilt, list) or len(tilt) != 2:
                raise MissionError(f"{src}: {where} tilt_rad must be [forward, right]")
            fr = tuple(_num(src, f"{where} tilt_rad", x, -MAX_TILT_RAD, MAX_TILT_RAD) for x in tilt)
            if math.hypot(*fr) > MAX_TILT_RAD:
                raise MissionError(f"{src}: {where} tilt_rad must be at most {MAX_TILT_RAD:g} rad in all")
            duration = _num(src, f"{where} duration_s", seg["duration_s"], 0.02, 5.0)  # open loop: short
            out.append(Segment("attitude", duration, tilt_rad=fr))
        else:
            out.append(Segment("hold", duration))
    return Mission(name, tuple(out))


def velocity_command_problem(mission: Mission, velocity_command: bool) -> str | None:
    """Why ``mission`` cannot be flown by the autopilot's own velocity loop (None when it can)."""
    if velocity_command and mission.has_attitude:
        return (f"mission {mission.name!r}: attitude segments are flown by flightctl's own setpoints, "
                "not with --px4-velocity")
    return None


def mission_to_dict(mission: Mission) -> dict:
    """The TOML document of ``mission`` (``mission_from_dict`` reads it back unchanged)."""
    fields = {"velocity": ("velocity_ned_mps",), "sine": ("axis", "amplitude_mps", "period_s"), "hold": (),
              "position": ("position_ned_m", "kp_per_s", "max_speed_mps"), "attitude": ("tilt_rad",)}
    segs = []
    for seg in mission.segments:
        doc = {"kind": seg.kind, "duration_s": seg.duration_s}
        for name in fields[seg.kind]:
            value = getattr(seg, name)
            doc[name] = list(value) if isinstance(value, tuple) else value
        segs.append(doc)
    return {"name": mission.name, "segment": segs}


def load_mission(path: str | Path) -> Mission:
    path = Path(path)
    doc = read_toml(path, MissionError)
    return mission_from_dict(doc, str(path))


def resolve_mission(name_or_path: str | Path, also: tuple[str, ...] = ()) -> Path:
    """The mission file every command that takes a mission flies (``fly --mission``, ``mission
    run``, ``compare --mission``): a file, read as given, or the name of a shipped mission
    (``tracking`` or ``tracking.toml``, flightctl/builtin_missions/) from any directory.

    ``also``: names the caller handles itself (``mission run payload``), listed in the error.
    Raises :class:`MissionError` (one line) naming the shipped missions.
    """
    from flightctl.builtin_missions import NAMES, builtin_path

    path = Path(name_or_path)
    if path.is_file():
        return path
    if len(path.parts) == 1:
        shipped = builtin_path(path.stem if path.suffix == ".toml" else path.name)
        if shipped is not None:
            return shipped
    raise MissionError(f"no mission {str(name_or_path)!r}: give a mission TOML file or one of {', '.join(NAMES + also)}")
