"""Readers for identification: PX4 ULog files (pyulog) and flightctl flight records (CSV).

All file I/O of ``flightctl.ident`` lives here. Every reader returns a
:class:`~flightctl.ident.signals.FlightData` on the controller-rate grid, or raises
:class:`LogError` with one line that names the file and what is missing.

ULog topics used:

- ``vehicle_attitude`` (``q``; ``timestamp_sample`` when present: the time the IMU sample was
  taken, which is what the attitude lag is measured against)
- ``vehicle_attitude_setpoint`` (``q_d``)
- velocity from ``vehicle_local_position`` (``vx, vy`` where ``v_xy_valid``; the estimate the
  position controller, and flightctl's runtime over MAVLink, sees) or, with
  ``velocity="gps"``, ``sensor_gps`` / ``vehicle_gps_position`` (``vel_n_m_s, vel_e_m_s`` where
  ``vel_ned_valid`` and a 3D fix)
- airborne: ``vehicle_land_detected.landed`` and armed (``actuator_armed.armed`` or
  ``vehicle_status.arming_state == 2``)
"""

from __future__ import annotations

import contextlib
import csv
import io
import mmap
import struct
from pathlib import Path
from typing import Any

import numpy as np

from flightctl.ident.record import RECORD_COLUMNS, RECORD_RATE_HZ
from flightctl.ident.signals import (
    FlightData,
    clean_time_us,
    quat_to_euler_rad,
    resample_hold,
    resample_linear,
    uniform_grid_s,
)

ULOG_MAGIC = b"ULog\x01\x12\x35"
CONTROL_RATE_HZ = RECORD_RATE_HZ
MAX_GAP_S = 0.5  # a topic silent for longer than this is a dropout, not something to interpolate
MAX_RECORD_SPAN_S = 24 * 3600.0  # a log's or record's time range: longer is a clock jump, not a flight
MAX_RECORD_VALUE = 1e6  # |cell| above this (rad, m/s) is not a measurement: invalid, like an empty cell
ARMING_STATE_ARMED = 2  # vehicle_status.arming_state (same value in old and new PX4)
VELOCITY_SOURCES = ("local", "gps")
AUTOPILOT_THRUST_MAX_AGE_S = 0.1  # a record's autopilot_thrust older than this is not the tick's collective

_ULOG_TOPICS = [
    "vehicle_attitude",
    "vehicle_attitude_setpoint",
    "vehicle_local_position",
    "sensor_gps",
    "vehicle_gps_position",
    "vehicle_status",
    "actuator_armed",
    "vehicle_land_detected",
    "vehicle_thrust_setpoint",
    "hover_thrust_estimate",
]


class LogError(ValueError):
    """A log cannot be used for identification (one line: file and what is missing)."""


def read_flight(path: str | Path, rate_hz: float = CONTROL_RATE_HZ, velocity: str = "local") -> FlightData:
    """Read a ULog or a flight-record CSV, chosen by content (the ULog magic bytes)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            head = fh.read(len(ULOG_MAGIC))
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({exc.strerror or exc.__class__.__name__})") from None
    if head == ULOG_MAGIC:
        return read_ulog(path, rate_hz, velocity)
    from flightctl.viewer.mcap_record import is_mcap

    if is_mcap(path):  # flight.mcap: the same record, rebuilt from its topics
        if velocity != "local":
            raise LogError(f"{path}: a flight record has only the controller's velocity (no --velocity {velocity})")
        return read_record_csv(path, rate_hz)
    if _looks_like_record(path):
        if velocity != "local":
            raise LogError(f"{path}: a flight record has only the controller's velocity (no --velocity {velocity})")
        return read_record_csv(path, rate_hz)
    raise LogError(f"{path}: not a PX4 ULog file (no ULog header) nor a flightctl flight record (no t_s column)")


# ---------------------------------------------------------------------------------------------
# ULog


_DEFINITION_TYPES = b"BFIMPQ"  # the definitions-section messages pyulog parses
_DATA_SECTION_TYPES = b"ALC"  # the first of these ends the definitions section


def _check_definitions(path: Path) -> None:
    """Refuse a definitions section that would make pyulog read it for ever.

    pyulog (1.3.0) steps past a message of unknown type with size 0, over 10000 or type 0 by
    reading it and seeking back to one byte after its start; when that message claims more bytes
    than the file has left, the seek lands at or before where it started, and a walk that comes
    back to a position repeats for ever. Walk the section exactly as pyulog does (its data
    section stops at a short read instead) and refuse a file whose walk would come back to
    where such a seek landed before (every loop passes through one).
    """
    with path.open("rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        end, pos, landings = len(buf), 16, set()
        while 0 <= pos and pos + 3 <= end:
            msg_size, msg_type = struct.unpack_from("<HB", buf, pos)
            if msg_type in _DATA_SECTION_TYPES:
                return
            if msg_type not in _DEFINITION_TYPES and (msg_type == 0 or msg_size == 0 or msg_size > 10000):
                short = msg_size - min(msg_size, end - pos - 3)  # bytes the file lacks
                pos += 1 - short  # pyulog's seek back
                if short:
                    if pos in landings:
                        raise LogError(f"{path}: not a readable ULog file (corrupt definitions section:"
                                       f" reading it would loop at byte {pos})")
                    landings.add(pos)
            else:
                pos += 3 + msg_size


def _load_ulog(path: Path) -> tuple[Any, list[str]]:
    """Parse with pyulog; its corruption warnings (printed to stdout) become notes."""
    from pyulog import ULog  # imported here: only the ULog path needs it

    _check_definitions(path)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            ulog = ULog(str(path), _ULOG_TOPICS)
    except Exception as exc:  # pyulog raises bare Exception/struct.error/IndexError on junk
        raise LogError(f"{path}: not a readable ULog file ({exc.__class__.__name__}: {exc})".splitlines()[0]) from None
    notes = []
    if getattr(ulog, "file_corruption", False) or "corrupt" in captured.getvalue():
        notes.append(f"{path.name}: corrupt data in the log, pyulog skipped it and parsed the rest")
    return ulog, notes


def _topic(ulog: Any, name: str, fields: tuple[str, ...] = ()) -> dict[str, np.ndarray] | None:
    """First instance of a topic with data and the ``fields`` the caller reads, or None (a
    corrupt format can lack any field, ``timestamp`` included)."""
    for d in sorted(ulog.data_list, key=lambda d: d.multi_id):
        if d.name == name and len(d.data.get("timestamp", ())) > 0 and all(f in d.data for f in fields):
            return d.data
    return None


def _times_s(data: dict[str, np.ndarray], t0_us: int, prefer_sample: bool) -> tuple[np.ndarray, np.ndarray]:
    """(sorted sample indices, times in s since t0). ``timestamp_sample`` when asked and sane."""
    t_us = data["timestamp"].astype(np.int64)
    if prefer_sample and "timestamp_sample" in data:
        ts = data["timestamp_sample"].astype(np.int64)
        # a sample time is at most a few ms before publication; anything else is not usable
        if np.all((ts > 0) & (ts <= t_us) & (t_us - ts < 100_000)):
            t_us = ts
    keep = clean_time_us(t_us)
    return keep, (t_us[keep] - t0_us) / 1e6


def _quat(data: dict[str, np.ndarray], prefix: str, keep: np.ndarray) -> np.ndarray:
    return np.column_stack([data[f"{prefix}[{i}]"][keep].astype(float) for i in range(4)])


def _airborne_ulog(ulog: Any, path: Path, t0_us: int, grid_s: np.ndarray) -> np.ndarray:
    """Armed and not landed, on the grid; raises if the log has no flight."""
    armed_src = _topic(ulog, "actuator_armed", ("armed",))
    status = _topic(ulog, "vehicle_status", ("arming_state",))
    land = _topic(ulog, "vehicle_land_detected", ("landed",))
    if armed_src is None and status is None and land is None:
        raise LogError(f"{path}: no vehicle_land_detected, actuator_armed or vehicle_status topic (cannot tell when it flew)")
    armed = np.ones(grid_s.shape, dtype=bool)
    ever_armed = True
    if armed_src is not None:
        keep, t = _times_s(armed_src, t0_us, False)
        flag = armed_src["armed"][keep].astype(float)
        armed = resample_hold(t, flag, grid_s, before=flag[0]) > 0.5
        ever_armed = bool(np.any(flag > 0.5))
    elif status is not None:
        keep, t = _times_s(status, t0_us, False)
        flag = (status["arming_state"][keep] == ARMING_STATE_ARMED).astype(float)
        armed = resample_hold(t, flag, grid_s, before=flag[0]) > 0.5
        ever_armed = bool(np.any(flag > 0.5))
    if not ever_armed:
        raise LogError(f"{path}: no flight in this log (never armed)")
    airborne = armed
    if land is not None:
        keep, t = _times_s(land, t0_us, False)
        landed = land["landed"][keep].astype(float)
        airborne = armed & (resample_hold(t, landed, grid_s, before=landed[0]) < 0.5)
    if not np.any(airborne):
        raise LogError(f"{path}: no flight in this log (armed but vehicle_land_detected never left 'landed')")
    return airborne


def _velocity_ulog(ulog: Any, path: Path, t0_us: int, grid_s: np.ndarray, velocity: str) -> tuple[np.ndarray, np.ndarray, str]:
    """(vn, ve) on the grid, NaN where invalid, and a name of the source for messages."""
    nan = np.full(grid_s.shape, np.nan)
    if velocity == "local":
        lp = _topic(ulog, "vehicle_local_position", ("vx", "vy"))
        if lp is None:
            return nan, nan, "vehicle_local_position (topic missing)"
        keep, t = _times_s(lp, t0_us, True)
        valid = lp["v_xy_valid"][keep].astype(float) if "v_xy_valid" in lp else np.ones(keep.size)
        vn, ve = lp["vx"][keep].astype(float), lp["vy"][keep].astype(float)
        name = "vehicle_local_position (v_xy_valid)"
    elif velocity == "gps":
        # the logger often keeps sensor_gps at 1 Hz and vehicle_gps_position at the receiver
        # rate (or the reverse): take whichever has more samples
        needs = ("vel_e_m_s", "vel_ned_valid", "fix_type")  # and vel_n_m_s, below
        found = [(t, _topic(ulog, t, needs)) for t in ("sensor_gps", "vehicle_gps_position")]
        found = [(t, d) for t, d in found if d is not None and "vel_n_m_s" in d]
        if not found:
            return nan, nan, "sensor_gps / vehicle_gps_position (topics missing)"
        topic, gps = max(found, key=lambda td: len(td[1]["timestamp"]))
        keep, t = _times_s(gps, t0_us, True)
        valid = (gps["vel_ned_valid"][keep] > 0) & (gps["fix_type"][keep] >= 3)
        valid = valid.astype(float)
        vn, ve = gps["vel_n_m_s"][keep].astype(float), gps["vel_e_m_s"][keep].astype(float)
        name = f"{topic} (vel_ned_valid, 3D fix)"
    else:
        raise LogError(f"velocity source must be one of {', '.join(VELOCITY_SOURCES)} (got {velocity!r})")
    if t.size > 1 and np.median(np.diff(t)) > MAX_GAP_S:
        # valid but logged too rarely to resample: say so rather than "invalid"
        name = f"{name.split(' (')[0]} logged only every {np.median(np.diff(t)):.1f} s (needs <= {MAX_GAP_S} s)"
    vn = np.where(valid > 0.5, vn, np.nan)
    ve = np.where(valid > 0.5, ve, np.nan)
    # NaNs (invalid samples) are holes: the linear resampler treats the interval around them as a gap
    vn_g = resample_linear(t, vn, grid_s, MAX_GAP_S)
    ve_g = resample_linear(t, ve, grid_s, MAX_GAP_S)
    valid_g = resample_hold(t, valid, grid_s, before=0.0) > 0.5
    return np.where(valid_g, vn_g, np.nan), np.where(valid_g, ve_g, np.nan), name


def read_ulog(path: str | Path, rate_hz: float = CONTROL_RATE_HZ, velocity: str = "local") -> FlightData:
    """Read a PX4 ULog into :class:`FlightData` (see the module docstring for the topics)."""
    path = Path(path)
    ulog, notes = _load_ulog(path)
    att = _topic(ulog, "vehicle_attitude")
    sp = _topic(ulog, "vehicle_attitude_setpoint")
    for name, data, field in (("vehicle_attitude", att, "q"), ("vehicle_attitude_setpoint", sp, "q_d")):
        if data is None:
            raise LogError(f"{path}: missing topic {name} (needed for the attitude fit)")
        if any(f"{field}[{i}]" not in data for i in range(4)):
            raise LogError(f"{path}: topic {name} has no {field} field")
    # time zero: the first data sample (the header's start time can be 0 or stale)
    t0_us = int(min(att["timestamp"][att["timestamp"] > 0].min(), sp["timestamp"][sp["timestamp"] > 0].min()))
    keep_a, t_a = _times_s(att, t0_us, True)
    keep_s, t_sp = _times_s(sp, t0_us, False)
    if t_a.size < 2 or t_sp.size < 2:
        raise LogError(f"{path}: too few vehicle_attitude / vehicle_attitude_setpoint samples")
    t_from, t_to = max(t_a[0], t_sp[0]), min(t_a[-1], t_sp[-1])
    if t_to - t_from > MAX_RECORD_SPAN_S:  # the grid would not fit in memory: corrupt timestamps
        raise LogError(f"{path}: vehicle_attitude and vehicle_attitude_setpoint span {t_to - t_from:.3g} s together, "
                       f"more than {MAX_RECORD_SPAN_S:.0f} s (corrupt timestamps?)")
    grid_s = uniform_grid_s(t_from, t_to, rate_hz)
    if grid_s.size < 2:
        raise LogError(f"{path}: vehicle_attitude and vehicle_attitude_setpoint do not overlap in time")

    roll, pitch, yaw = quat_to_euler_rad(_quat(att, "q", keep_a))
    roll_sp, pitch_sp, _ = quat_to_euler_rad(_quat(sp, "q_d", keep_s))
    airborne = _airborne_ulog(ulog, path, t0_us, grid_s)
    vn, ve, vsrc = _velocity_ulog(ulog, path, t0_us, grid_s, velocity)

    def on_grid(t: np.ndarray, x: np.ndarray) -> np.ndarray:
        return resample_linear(t, x, grid_s, MAX_GAP_S)

    vd, thrust, hover = _vertical_ulog(ulog, t0_us, grid_s)
    return FlightData(
        source=str(path),
        rate_hz=rate_hz,
        t_s=grid_s,
        vd_mps=vd,
        thrust_norm=thrust,
        hover_thrust=hover,
        roll_rad=on_grid(t_a, roll),
        pitch_rad=on_grid(t_a, pitch),
        # unwrap before interpolating so +pi/-pi does not average to 0
        yaw_rad=on_grid(t_a, np.unwrap(yaw)),
        roll_sp_rad=on_grid(t_sp, roll_sp),
        pitch_sp_rad=on_grid(t_sp, pitch_sp),
        vn_mps=vn,
        ve_mps=ve,
        airborne=airborne,
        velocity_source=vsrc,
        notes=tuple(notes),
    )


def _vertical_ulog(ulog: Any, t0_us: int, grid_s: np.ndarray) -> tuple[np.ndarray | None, ...]:
    """The vertical axis' signals on the grid, None where the log lacks them: ``vehicle_local_position.vz``
    (where ``v_z_valid``), the collective ``|vehicle_thrust_setpoint.xyz[2]|`` and the hover thrust
    (``hover_thrust_estimate.hover_thrust``, else the MPC_THR_HOVER parameter)."""
    lp = _topic(ulog, "vehicle_local_position", ("vz",))
    ts = _topic(ulog, "vehicle_thrust_setpoint", ("xyz[2]",))
    if lp is None or ts is None:
        return None, None, None
    keep, t = _times_s(lp, t0_us, True)
    vz = lp["vz"][keep].astype(float)
    if "v_z_valid" in lp:
        vz = np.where(lp["v_z_valid"][keep] > 0, vz, np.nan)
    keep_t, t_t = _times_s(ts, t0_us, False)
    thrust = -ts["xyz[2]"][keep_t].astype(float)  # FRD: the collective pushes along -z
    hte = _topic(ulog, "hover_thrust_estimate", ("hover_thrust",))
    if hte is not None:
        keep_h, t_h = _times_s(hte, t0_us, False)
        hover = resample_hold(t_h, hte["hover_thrust"][keep_h].astype(float), grid_s, before=np.nan)
    else:
        param = ulog.initial_parameters.get("MPC_THR_HOVER")
        hover = np.full(grid_s.shape, float(param) if param is not None else np.nan)
    return (resample_linear(t, vz, grid_s, MAX_GAP_S), resample_linear(t_t, thrust, grid_s, MAX_GAP_S), hover)


# ---------------------------------------------------------------------------------------------
# flight record CSV


def _looks_like_record(path: Path) -> bool:
    try:
        with path.open("r", encoding="utf-8", newline="") as fh:
            header = next(csv.reader(fh), [])
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    return "t_s" in [h.strip() for h in header]


def read_record_csv(path: str | Path, rate_hz: float = CONTROL_RATE_HZ) -> FlightData:
    """Read a flightctl flight record (format: :mod:`flightctl.ident.record`).

    Rows are resampled onto an exact ``rate_hz`` grid (a no-op for a clean 50 Hz record);
    empty or ``nan`` velocity cells mean invalid; ``airborne`` defaults to all rows.
    """
    from flightctl.viewer.mcap_record import McapRecordError, open_record

    path = Path(path)
    try:
        with open_record(path) as fh:
            rows = list(csv.reader(fh))
    except McapRecordError as exc:
        raise LogError(str(exc)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{path}: cannot read flight record ({exc.__class__.__name__})") from None
    except csv.Error as exc:  # e.g. a cell past the csv module's field size limit
        raise LogError(f"{path}: not a readable flight record ({exc})") from None
    if not rows:
        raise LogError(f"{path}: empty flight record")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in RECORD_COLUMNS if c not in header]
    if missing:
        raise LogError(f"{path}: flight record has no column {missing[0]} (needs {', '.join(RECORD_COLUMNS)})")
    body = [r for r in rows[1:] if any(cell.strip() for cell in r)]
    if len(body) < 2:
        raise LogError(f"{path}: flight record has fewer than 2 rows")

    def column(name: str) -> np.ndarray:
        j = header.index(name)
        out = np.empty(len(body))
        for i, r in enumerate(body):
            cell = r[j].strip() if j < len(r) else ""
            if name == "airborne" and cell.lower() in ("true", "false"):
                cell = "1" if cell.lower() == "true" else "0"  # the contract says 1/0; accept booleans too
            try:
                out[i] = float(cell) if cell else np.nan
            except ValueError:
                raise LogError(f"{path}: row {i + 2} column {name}: not a number ({cell!r})") from None
        if name not in ("t_s", "airborne"):
            out[np.abs(out) > MAX_RECORD_VALUE] = np.nan  # 1e200 m/s would overflow the fits
        return out

    t = column("t_s")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise LogError(f"{path}: column t_s must be finite and increasing")
    if np.any(np.diff(t) == 0):
        # the runtime's clock stood still (telemetry cut, a lockstep vehicle no longer stepped): the
        # rows of one instant say nothing more in time; the first of them is kept
        keep = np.concatenate([[True], np.diff(t) > 0])
        body = [r for r, k in zip(body, keep) if k]
        if len(body) < 2:
            raise LogError(f"{path}: flight record has fewer than 2 rows at distinct times")
        t = column("t_s")
    with np.errstate(over="ignore"):  # a span past 1e308 s overflows to inf, refused below
        t = t - t[0]
    if not t[-1] <= MAX_RECORD_SPAN_S:  # the grid below would not fit in memory (or overflow)
        raise LogError(f"{path}: column t_s spans {t[-1]:.3g} s, more than {MAX_RECORD_SPAN_S:.0f} s (a clock jump?)")
    grid_s = uniform_grid_s(0.0, t[-1], rate_hz)
    # a record is already at the tick rate: allow just over a tick between rows
    gap_s = max(MAX_GAP_S, 1.5 / rate_hz)

    def on_grid(name: str) -> np.ndarray:
        x = column(name)
        out = resample_linear(t, x, grid_s, gap_s)
        # an empty cell is an invalid tick: keep it invalid rather than interpolate across it
        out[resample_hold(t, np.isfinite(x).astype(float), grid_s, before=0.0) < 0.5] = np.nan
        return out

    airborne = (
        resample_hold(t, column("airborne"), grid_s, before=0.0) > 0.5
        if "airborne" in header
        else np.ones(grid_s.shape, dtype=bool)
    )
    if not np.any(airborne):
        raise LogError(f"{path}: no flight in this record (airborne is 0 in every row)")
    yaw = column("yaw_rad")
    finite = np.isfinite(yaw)
    yaw[finite] = np.unwrap(yaw[finite])
    vertical = {k: on_grid(k) if k in header else None for k in ("vd_mps", "thrust_norm", "hover_thrust")}
    if vertical["thrust_norm"] is not None and "sent" in header and "mode" in header:
        # the collective the vehicle flew: flightctl's, sent in OFFBOARD (before, it only streams),
        # else the autopilot's own (its ATTITUDE_TARGET, when current: the take-off's climb, the landing)
        j = header.index("mode")
        flown = np.array([j < len(r) and r[j].strip() == "OFFBOARD" for r in body]) & (column("sent") > 0)
        thrust = np.where(flown, column("thrust_norm"), np.nan)
        if "autopilot_thrust" in header and "autopilot_target_age_s" in header:
            current = ~flown & (column("autopilot_target_age_s") <= AUTOPILOT_THRUST_MAX_AGE_S)
            thrust = np.where(current, column("autopilot_thrust"), thrust)
        vertical["thrust_norm"] = resample_linear(t, thrust, grid_s, gap_s)
    return FlightData(
        source=str(path),
        rate_hz=rate_hz,
        t_s=grid_s,
        roll_rad=on_grid("roll_rad"),
        pitch_rad=on_grid("pitch_rad"),
        yaw_rad=np.where(resample_hold(t, finite.astype(float), grid_s) > 0.5, resample_linear(t, yaw, grid_s, gap_s), np.nan),
        roll_sp_rad=on_grid("roll_sp_rad"),
        pitch_sp_rad=on_grid("pitch_sp_rad"),
        vn_mps=on_grid("vn_mps"),
        ve_mps=on_grid("ve_mps"),
        airborne=airborne,
        velocity_source="flight record (vn_mps, ve_mps)",
        **vertical,
    )
