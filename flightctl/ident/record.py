"""The flight-record CSV: what flightctl's runtime writes and ``flightctl identify`` reads.

This module is the single definition of the format (the runtime imports it to write records),
so it imports only the standard library and numpy.

Contract (one header line, then one row per 50 Hz control tick)::

    t_s,roll_rad,pitch_rad,yaw_rad,roll_sp_rad,pitch_sp_rad,vn_mps,ve_mps[,vd_mps][,airborne]

- ``t_s``: time of the tick (s), increasing; any origin (e.g. the vehicle's boot time). Rows of
  one instant (the clock stood still: a telemetry cut, a lockstep vehicle no longer stepped) are
  kept in the record; a reader takes the first of them.
- ``roll_rad, pitch_rad, yaw_rad``: measured attitude, PX4 Euler angles (Z-Y-X order) of the
  body FRD frame in NED (rad). Positive pitch is nose-up, positive roll is right wing down.
- ``roll_sp_rad, pitch_sp_rad``: the attitude target the vehicle's attitude loop was given on that
  tick (rad), same convention (the paper's ``theta_r``, before any conversion to a quaternion):
  the one flightctl sent, or, while the autopilot's own velocity loop flies (``--px4-velocity``),
  the autopilot's (its ATTITUDE_TARGET; empty when none arrived in the last 0.1 s).
- ``vn_mps, ve_mps``: horizontal velocity in NED (m/s) as the controller received it (so the
  measurement latency is what the identification sees); empty or ``nan`` when invalid.
- ``vd_mps`` (optional): down velocity (m/s).
- ``airborne`` (optional): 1 in flight, 0 on the ground; without it every row counts as airborne.

Extra columns are allowed and ignored, so the runtime can log more without breaking readers.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

RECORD_RATE_HZ = 50.0
"""Rate the runtime writes rows at (one per control tick)."""

RECORD_COLUMNS: tuple[str, ...] = (
    "t_s",
    "roll_rad",
    "pitch_rad",
    "yaw_rad",
    "roll_sp_rad",
    "pitch_sp_rad",
    "vn_mps",
    "ve_mps",
)
"""Required columns, in this order when written by flightctl."""

RECORD_OPTIONAL_COLUMNS: tuple[str, ...] = ("vd_mps", "airborne")
"""Optional columns, written after the required ones."""

RECORD_HEADER = ",".join(RECORD_COLUMNS + RECORD_OPTIONAL_COLUMNS)
"""The header line flightctl writes (all columns)."""


def format_record_row(
    t_s: float,
    roll_rad: float,
    pitch_rad: float,
    yaw_rad: float,
    roll_sp_rad: float,
    pitch_sp_rad: float,
    vn_mps: float,
    ve_mps: float,
    vd_mps: float = math.nan,
    airborne: bool = True,
) -> str:
    """One CSV row (no newline) in the column order of :data:`RECORD_HEADER`.

    Non-finite velocities are written as empty cells (invalid measurement).
    """

    def num(x: float) -> str:
        return repr(float(x)) if math.isfinite(x) else ""

    cells = [num(v) for v in (t_s, roll_rad, pitch_rad, yaw_rad, roll_sp_rad, pitch_sp_rad, vn_mps, ve_mps, vd_mps)]
    cells.append("1" if airborne else "0")
    return ",".join(cells)


def write_record_csv(path: str | Path, columns: Mapping[str, Sequence[float] | np.ndarray]) -> None:
    """Write a whole record from column arrays (keys: the required columns, optional ones if present)."""
    missing = [c for c in RECORD_COLUMNS if c not in columns]
    if missing:
        raise ValueError(f"flight record needs column {missing[0]}")
    n = len(columns["t_s"])
    vd = columns.get("vd_mps", np.full(n, math.nan))
    airborne = columns.get("airborne", np.ones(n, dtype=bool))
    lines = [RECORD_HEADER]
    for i in range(n):
        lines.append(
            format_record_row(
                *(float(columns[c][i]) for c in RECORD_COLUMNS),
                vd_mps=float(vd[i]),
                airborne=bool(airborne[i]),
            )
        )
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


class RecordWriter:
    """Streams a flight record one control tick at a time (header on open, a row per ``write``).

    For the runtime's 50 Hz loop: rows are buffered by the file object and flushed every
    ``flush_every`` rows, so a crash loses at most that many ticks and a tick never waits on a
    disk sync. Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, path: str | Path, flush_every: int = 50) -> None:
        self._fh = Path(path).open("w", encoding="utf-8", newline="")
        self._fh.write(RECORD_HEADER + "\n")
        self._flush_every = max(int(flush_every), 1)
        self._rows = 0

    def write(self, *args: float, **kwargs: float | bool) -> None:
        """Append one row; arguments as :func:`format_record_row`."""
        self._fh.write(format_record_row(*args, **kwargs) + "\n")
        self._rows += 1
        if self._rows % self._flush_every == 0:
            self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> "RecordWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
