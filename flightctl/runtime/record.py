"""The flight record: one CSV row per control tick, flushed at least once a second.

``latency_s`` is the time from the arrival of the telemetry the tick used (the lockstep batch
or the newest ATTITUDE) to its setpoint leaving the socket.

The columns start with the ones ``flightctl identify`` reads (``t_s, roll_rad, pitch_rad,
yaw_rad, roll_sp_rad, pitch_sp_rad, vn_mps, ve_mps, vd_mps, airborne``), so a flight can be
identified straight from its record. A crash or a kill loses at most the last second.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

COLUMNS = (
    "t_s", "roll_rad", "pitch_rad", "yaw_rad", "roll_sp_rad", "pitch_sp_rad", "vn_mps", "ve_mps", "vd_mps",
    "airborne",
    "wall_s", "vehicle_time_s", "mode", "state", "z_m", "x_m", "y_m", "velocity_fresh", "velocity_age_s",
    "target_vn_mps", "target_ve_mps", "target_fwd_mps", "target_right_mps", "v_fwd_mps", "v_right_mps",
    "est_fwd_theta_rad", "est_fwd_a_mps2", "est_fwd_v_mps", "est_fwd_vd_mps",
    "est_right_theta_rad", "est_right_a_mps2", "est_right_v_mps", "est_right_vd_mps",
    "ref_fwd_v_mps", "ref_right_v_mps", "sigma_fwd", "sigma_right", "u_fwd_rad", "u_right_rad",
    "yaw_sp_rad", "thrust_norm", "hover_thrust", "tilt_limited", "sent",
    "tick_lateness_s", "tick_period_s", "overruns", "latency_s", "cpu_s",
)


class FlightRecord:
    """Append-only CSV writer; :meth:`write` takes a dict with (a subset of) :data:`COLUMNS`."""

    def __init__(self, path: Path, flush_interval_s: float = 0.5):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "x", newline="", encoding="utf-8")  # one flight per file: never overwrite
        self._w = csv.DictWriter(self._f, fieldnames=COLUMNS, extrasaction="ignore", restval="")
        self._w.writeheader()
        self._flush_interval_s = flush_interval_s
        self._last_flush_s = -math.inf
        self.rows = 0

    def write(self, row: dict, now_s: float) -> None:
        self._w.writerow(row)
        self.rows += 1
        if now_s - self._last_flush_s >= self._flush_interval_s:
            self.flush()
            self._last_flush_s = now_s

    def flush(self) -> None:
        self._f.flush()
        os.fsync(self._f.fileno())  # survive a kill -9 / power loss of the process, not just exit

    def close(self) -> None:
        if not self._f.closed:
            self.flush()
            self._f.close()
