"""The flight record: one CSV row per control tick, flushed at least once a second.

``latency_s`` is the time from the arrival of the telemetry the tick used (the lockstep batch
or the newest ATTITUDE) to its setpoint leaving the socket.

The columns start with the ones ``flightctl identify`` reads (``t_s, roll_rad, pitch_rad,
yaw_rad, roll_sp_rad, pitch_sp_rad, vn_mps, ve_mps, vd_mps, airborne``), so a flight can be
identified straight from its record. A crash or a kill loses at most the last second.
"""

from __future__ import annotations

import csv
import io
import math
import os
import time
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
    "tick_lateness_s", "tick_period_s", "overruns", "latency_s", "cpu_s", "velocity_source", "velocity_gated",
    "skipped_periods",
)


class FlightRecord:
    """Append-only CSV writer; :meth:`write` takes a dict with (a subset of) :data:`COLUMNS`.

    Rows collect in memory as text and go to the file in one ``write`` per flush, so the file only
    ever holds whole rows: a ``kill -9`` loses at most the last ``flush_interval_s``, never tears a row.
    """

    def __init__(self, path: Path, flush_interval_s: float = 0.5):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)  # one flight per file: never overwrite
        self._buf = io.StringIO()
        self._w = csv.DictWriter(self._buf, fieldnames=COLUMNS, extrasaction="ignore", restval="", lineterminator="\r\n")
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
        data = self._buf.getvalue().encode("utf-8")
        if data:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            self._buf.seek(0)
            self._buf.truncate()
        os.fsync(self._fd)  # survive a kill -9 / power loss of the process, not just exit

    def close(self) -> None:
        if self._fd is not None:
            self.flush()
            os.close(self._fd)
            self._fd = None


_EST = ("theta_rad", "a_mps2", "v_mps", "vd_mps")


def tick_row(t_s: float, wall_s: float, deadline_s: float, tm, mode: str, state: str, sent: bool, overruns: int,
             inp=None, out=None, latency_s: float | None = None, period_s: float | None = None,
             velocity_source: str = "", skipped_periods: int = 0) -> dict:
    """One record row: the tick's timing, what the vehicle said (``tm``, ``inp``) and what the
    control loop did (``out``, a :class:`~flightctl.runtime.flight_control.TickOutput`)."""
    row = {"t_s": f"{t_s:.4f}", "wall_s": f"{wall_s:.6f}", "vehicle_time_s": f"{tm.vehicle_time_s:.3f}",
           "mode": mode, "state": state, "sent": int(sent), "tick_lateness_s": f"{wall_s - deadline_s:.6f}",
           "overruns": overruns, "skipped_periods": skipped_periods, "cpu_s": f"{time.process_time():.4f}",  # this process's CPU: the loop's cost
           "airborne": int(tm.airborne)}
    if latency_s is not None:
        row["latency_s"] = f"{latency_s:.6f}"
    if period_s is not None:
        row["tick_period_s"] = f"{period_s:.6f}"
    if inp is not None:
        row.update(velocity_source=velocity_source, roll_rad=inp.roll_rad, pitch_rad=inp.pitch_rad, yaw_rad=inp.yaw_rad, vn_mps=inp.vn_mps,
                   ve_mps=inp.ve_mps, vd_mps=inp.vd_mps, z_m=inp.z_m, velocity_fresh=int(inp.velocity_fresh),
                   target_vn_mps=inp.target_vn_mps, target_ve_mps=inp.target_ve_mps,
                   x_m=tm.position.x_m, y_m=tm.position.y_m,
                   velocity_age_s=f"{tm.vehicle_time_s - tm.position.time_boot_s:.3f}")
    if out is not None:
        row.update(roll_sp_rad=out.roll_sp_rad, pitch_sp_rad=out.pitch_sp_rad, yaw_sp_rad=out.yaw_sp_rad,
                   thrust_norm=out.thrust_norm, hover_thrust=out.hover_thrust,
                   target_fwd_mps=out.target_fwd_mps, target_right_mps=out.target_right_mps,
                   v_fwd_mps=out.v_fwd_mps, v_right_mps=out.v_right_mps, u_fwd_rad=out.u_fwd_rad,
                   u_right_rad=out.u_right_rad, tilt_limited=int(out.tilt_limited),
                   ref_fwd_v_mps=out.ref_fwd_v_mps, ref_right_v_mps=out.ref_right_v_mps, sigma_fwd=out.sigma_fwd,
                   sigma_right=out.sigma_right, velocity_gated=int(out.velocity_gated),
                   **{f"est_fwd_{k}": v for k, v in zip(_EST, out.est_fwd)},
                   **{f"est_right_{k}": v for k, v in zip(_EST, out.est_right)})
    return row
