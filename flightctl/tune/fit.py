"""The tune's step 2: what the excitation flights say about the vehicle, or why they say too little.

Pure but for reading flight records: the records of the excitation phases in, a
:class:`TuneFit` out (the model for the gains file, each axis' fit with its R^2 and 95 %
intervals, the hover check, the hover thrust), or a :class:`TuneRefused` naming what is
missing and what to fly instead. Every phase is identified on its own mission window (the
rows flightctl streamed in OFFBOARD), axis by axis, by :func:`flightctl.ident.identify.identify_axis`;
the axes of all phases are combined by their confidence (inverse-variance weighted mean) for
the drag and the velocity lag, and the attitude loop is taken from the doublets flightctl flew
itself when they pass the bounds: its setpoints reach the vehicle over the link, with the link's
delay, which the autopilot's internal setpoint never sees.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightctl.ident.identify import AxisResult, IdentError, combined_model, identify_axis
from flightctl.ident.logs import LogError, read_flight
from flightctl.run_metrics import load_mission_rows

# what a fit must reach to be designed on (the bounds the refusals name)
MIN_ATTITUDE_R2 = 0.85  # the dead-time attitude fit, every axis of every phase used
MIN_VELOCITY_R2 = 0.85
MAX_REL_CI = 0.35  # 95 % half-width of K_att, T_att and the drag, relative to the value ...
ABS_CI = {"K_att": 0.0, "T_att": 0.01, "drag": 0.05}  # ... plus this (a drag of 0.1 1/s barely matters to the design)
HOLD_CHECK_S = 5.0  # the excitation's first hold: the hover check
MAX_HOLD_SPEED_RMS_MPS = 0.5  # a vehicle that cannot hold still this well cannot be identified
MAX_HOLD_DRIFT_M = 2.5
OWN_SETPOINT_PHASES = ("doublets",)  # phases whose attitude setpoints flightctl sent itself
HOVER_MAX_VD_MPS = 0.3  # the autopilot's collective is its hover thrust only while it holds height


class TuneRefused(Exception):
    """The flights cannot give a design: one line, with what to fly instead."""


@dataclass(frozen=True)
class HoverCheck:
    """How still the vehicle held at the start of the excitation (its autopilot holding zero velocity)."""

    speed_rms_mps: float
    drift_m: float
    duration_s: float

    @property
    def ok(self) -> bool:
        return self.speed_rms_mps <= MAX_HOLD_SPEED_RMS_MPS and self.drift_m <= MAX_HOLD_DRIFT_M

    def problem(self) -> str | None:
        if self.ok:
            return None
        return (f"the vehicle does not hold its position: in the {self.duration_s:.0f} s hover check its speed was "
                f"{self.speed_rms_mps:.2f} m/s RMS (bound {MAX_HOLD_SPEED_RMS_MPS:g}) and it drifted "
                f"{self.drift_m:.1f} m (bound {MAX_HOLD_DRIFT_M:g}); tune in calm air, with the position estimate "
                "healthy")


@dataclass(frozen=True)
class PhaseFit:
    phase: str
    record: str
    window_s: tuple[float, float]
    axes: tuple[AxisResult, ...]


@dataclass(frozen=True)
class TuneFit:
    """What the tune designs on: ``model`` (keys of :class:`~flightctl.gains.ModelParams`)."""

    model: dict[str, float]
    phases: tuple[PhaseFit, ...]
    hover: HoverCheck | None
    hover_thrust: float | None
    warnings: tuple[str, ...] = field(default=())
    link_delay_s: float | None = None  # how much later flightctl's own setpoints meet the attitude loop

    def summary(self) -> dict:
        """JSON-ready: the model and every axis' figures (no arrays)."""
        return {"model": dict(self.model), "hover_check": None if self.hover is None else {
                    "speed_rms_mps": self.hover.speed_rms_mps, "drift_m": self.hover.drift_m, "ok": self.hover.ok},
                "hover_thrust": self.hover_thrust, "link_delay_s": self.link_delay_s, "warnings": list(self.warnings),
                "phases": [{"phase": p.phase, "record": p.record, "window_s": list(p.window_s),
                            "axes": [axis_summary(a) for a in p.axes]} for p in self.phases]}


def axis_summary(r: AxisResult) -> dict:
    a, v = r.attitude_delayed, r.velocity
    out = {"axis": r.axis, "k_att": a.k_att, "k_att_ci95": a.k_att_ci95, "t_att_s": a.t_att_s,
           "t_att_ci95_s": a.t_att_ci95_s, "t_delay_s": a.delay_s, "t_delay_ci95_s": a.delay_ci95_s,
           "attitude_r2": a.quality.r2, "first_order_r2": r.attitude.quality.r2, "excitation_rad": a.excitation_rad}
    if v is not None:
        out.update(drag_per_s=v.drag_per_s, drag_ci95_per_s=v.drag_ci95_per_s, c_v=v.c_v, c_v_ci95=v.c_v_ci95,
                   t_d_s=v.t_d_s, t_d_ci95_s=v.t_d_ci95_s, velocity_r2=v.quality.r2)
    return out


def _column(path: Path, name: str, states: tuple[str, ...]) -> np.ndarray:
    out = []
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row.get("state") in states and row.get("mode") == "OFFBOARD":
                cell = row.get(name, "")
                out.append(float(cell) if cell not in ("", None) else math.nan)
    return np.asarray(out, dtype=float)


def mission_window_s(record: Path) -> tuple[float, float]:
    """The record's mission ticks, as (from, to) in s since the record's first row (identify's --from/--to)."""
    t0, first, last = None, None, None
    with open(record, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            t = float(row["t_s"])
            t0 = t if t0 is None else t0
            if row.get("state") == "mission" and row.get("mode") == "OFFBOARD":
                first = t if first is None else first
                last = t
    if first is None or last is None or t0 is None:
        raise TuneRefused(f"{record}: no mission was flown (no OFFBOARD mission rows)")
    return first - t0, last - t0


def hover_check(record: Path, hold_s: float = HOLD_CHECK_S) -> HoverCheck:
    """Speed RMS and drift over the first ``hold_s`` of the mission (a hold at zero velocity)."""
    rows = load_mission_rows(record)
    t = rows["t_s"]
    if t.size == 0:
        raise TuneRefused(f"{record}: no mission was flown (no OFFBOARD mission rows)")
    m = (t >= 1.0) & (t <= hold_s)  # the first second: the hand-over's own transient
    speed = np.hypot(rows["vn_mps"][m], rows["ve_mps"][m])
    x, y = rows["x_m"][m], rows["y_m"][m]
    drift = float(np.nanmax(np.hypot(x - x[0], y - y[0]))) if x.size else math.nan
    return HoverCheck(float(np.sqrt(np.nanmean(speed ** 2))) if speed.size else math.nan, drift, hold_s)


def hover_thrust(record: Path) -> float | None:
    """The autopilot's collective (ATTITUDE_TARGET thrust) while it held height in the mission, or None."""
    thrust = _column(record, "autopilot_thrust", ("mission",))
    vd = _column(record, "vd_mps", ("mission",))
    ok = np.isfinite(thrust) & (np.abs(vd) < HOVER_MAX_VD_MPS)
    return float(np.median(thrust[ok])) if np.count_nonzero(ok) >= 25 else None


def identify_phase(phase: str, record: Path, mass_kg: float, gravity_mps2: float, rate_hz: float) -> PhaseFit:
    """Both horizontal axes of one phase's mission window."""
    t_from, t_to = mission_window_s(record)
    try:
        data = read_flight(record, rate_hz)
        with np.errstate(all="ignore"):  # a flat signal's intervals are inf/nan: reported, not warned about
            axes = tuple(identify_axis(data, a, mass_kg, gravity_mps2, t_from, t_to) for a in ("x", "y"))
    except (LogError, IdentError) as exc:
        raise TuneRefused(f"{phase}: {exc}") from None
    return PhaseFit(phase, str(record), (t_from, t_to), axes)


def identify_log(path: Path, mass_kg: float, gravity_mps2: float, rate_hz: float) -> PhaseFit:
    """Both axes of a log flown before (a PX4 ULog or a flight record): the whole airborne part
    (a flightctl record's OFFBOARD mission window when it has one)."""
    window: tuple[float | None, float | None] = (None, None)
    if Path(path).suffix.lower() == ".csv":
        try:
            window = mission_window_s(Path(path))
        except (TuneRefused, KeyError, ValueError, OSError):
            window = (None, None)  # not a record of flightctl's (or no mission in it): every airborne sample
    try:
        data = read_flight(path, rate_hz)
        with np.errstate(all="ignore"):  # a flat signal's intervals are inf/nan: reported, not warned about
            axes = tuple(identify_axis(data, a, mass_kg, gravity_mps2, *window) for a in ("x", "y"))
    except (LogError, IdentError) as exc:
        raise TuneRefused(str(exc)) from None
    return PhaseFit("log", str(path), (window[0] or 0.0, window[1] or float(data.t_s[-1])), axes)


def _problems(p: PhaseFit) -> tuple[list[str], list[str]]:
    """Why a phase's attitude fit, and why its velocity fit, is not good enough to design on
    (two lists; empty: good enough)."""
    att, vel = [], []
    for r in p.axes:
        excitation = [w for w in r.warnings if "barely excited" in w and "attitude" in w]
        if excitation:
            att.append(f"{p.phase}: {excitation[0]}: no excitation to identify from; fly the tune's excitation "
                       "(doublets on each axis) or a log with steps of at least 1 m/s")
            vel.append(att[-1])
            continue
        a, v = r.attitude_delayed, r.velocity
        if a.quality.r2 < MIN_ATTITUDE_R2:
            att.append(f"{p.phase}: axis {r.axis}: the attitude model explains too little (R^2 {a.quality.r2:.2f} < "
                       f"{MIN_ATTITUDE_R2:g}); fly larger, sharper doublets, in calm air")
        att += _ci_problems(p.phase, r.axis, (("K_att", a.k_att, a.k_att_ci95), ("T_att", a.t_att_s, a.t_att_ci95_s)))
        if v is None:
            vel.append(f"{p.phase}: {r.velocity_error}")
            continue
        if any("velocity barely excited" in w for w in r.warnings):
            vel.append(f"{p.phase}: axis {r.axis}: velocity barely excited; fly velocity doublets of at least 1 m/s")
        if v.quality.r2 < MIN_VELOCITY_R2:
            vel.append(f"{p.phase}: axis {r.axis}: the velocity model explains too little (R^2 {v.quality.r2:.2f} < "
                       f"{MIN_VELOCITY_R2:g}); fly longer doublets, in calm air")
        vel += _ci_problems(p.phase, r.axis, (("drag", v.drag_per_s, v.drag_ci95_per_s),))
    return att, vel


def _ci_problems(phase: str, axis: str, items) -> list[str]:
    out = []
    for name, value, ci in items:
        bound = MAX_REL_CI * abs(value) + ABS_CI[name]
        if not (math.isfinite(ci) and ci <= bound):
            out.append(f"{phase}: axis {axis}: {name} poorly determined ({value:.3g} +/- {ci:.2g}, bound "
                       f"+/- {bound:.2g}); fly the excitation longer")
    return out


def _attitude_loop(att_ok: list[PhaseFit]) -> tuple[dict[str, float], float | None]:
    """K_att, T_att and the dead time flightctl's own setpoints meet.

    The autopilot's excitation (long, large) determines the loop's shape best; the doublets
    flightctl flew itself see it through the link, one or two ticks later. The dead time is the
    excitation's plus what the doublets' response lags behind it, measured on ``T_att + tau``
    (the response's mean delay, which the fits determine far better than ``T_att`` and ``tau``
    apart: PX4 SIH hexacopter, 0.245 s from the excitation, 0.261-0.263 s from the doublets)."""
    own = [p for p in att_ok if p.phase in OWN_SETPOINT_PHASES]
    other = [p for p in att_ok if p.phase not in OWN_SETPOINT_PHASES]
    keys = ("k_att", "t_att_s", "t_delay_s")
    if not own or not other:
        loop = combined_model([r for p in own or other for r in p.axes], with_delay=True)
        return {k: loop[k] for k in keys}, None
    base = combined_model([r for p in other for r in p.axes], with_delay=True)
    seen = combined_model([r for p in own for r in p.axes], with_delay=True)
    link_s = max(0.0, (seen["t_att_s"] + seen["t_delay_s"]) - (base["t_att_s"] + base["t_delay_s"]))
    return {"k_att": base["k_att"], "t_att_s": base["t_att_s"], "t_delay_s": base["t_delay_s"] + link_s}, link_s


def fit_phases(phases: list[PhaseFit], hover: HoverCheck | None = None, thrust: float | None = None) -> TuneFit:
    """The model from the phases whose fits pass the bounds: the attitude loop from those that
    pass its bounds (flightctl's own doublets first), the drag and lag from those that pass the
    velocity bounds; refused (the first reason, one line) when either has none."""
    if hover is not None and not hover.ok:
        raise TuneRefused(hover.problem())
    att_ok, vel_ok, att_bad, vel_bad = [], [], [], []
    for p in phases:
        att, vel = _problems(p)
        att_bad += att
        vel_bad += [w for w in vel if w not in att]
        if not att:
            att_ok.append(p)
        if not vel:
            vel_ok.append(p)
    if not att_ok:
        raise TuneRefused(att_bad[0] if att_bad else "no flight to identify from")
    if not vel_ok:
        raise TuneRefused(vel_bad[0] if vel_bad else "no flight to identify from")
    # what the other phases make up for is a note, not a reason to fly again
    warnings = [w.split("; fly")[0] + f" (not used: the attitude loop comes from {', '.join(q.phase for q in att_ok)})"
                for w in att_bad]
    warnings += [w.split("; fly")[0] + f" (not used: the drag and lag come from {', '.join(q.phase for q in vel_ok)})"
                 for w in vel_bad]
    model = combined_model([r for p in vel_ok for r in p.axes], with_delay=True)
    loop, link_s = _attitude_loop(att_ok)
    model.update(loop)
    model["t_d_s"] = max(model["t_d_s"], 0.001)  # the gains file's lower bound: PX4's EKF velocity has no lag
    used = [p for p in phases if p in att_ok or p in vel_ok]
    return TuneFit(model, tuple(used), hover, thrust, tuple(warnings), link_s)
