"""The flight record: one CSV row per control tick, handed to a disk-writer thread.

``latency_s`` is the time from the arrival of the telemetry the tick used (the lockstep batch
or the newest ATTITUDE) to its setpoint leaving the socket.

The columns start with the ones ``flightctl identify`` reads (``t_s, roll_rad, pitch_rad,
yaw_rad, roll_sp_rad, pitch_sp_rad, vn_mps, ve_mps, vd_mps, airborne``), so a flight can be
identified straight from its record. The tick formats its row (after its setpoint left) and
queues it as one chunk; a :class:`~flightctl.disk.DiskWriter` thread writes and syncs
the file, so the tick never waits on the disk. A ``kill -9`` loses at most the last fraction of
a second, a power loss about the last second; the file only holds whole rows but for the very
end after a kill.

Why the tick formats (:func:`format_row`, ~20 us a row on the 2-core development VM, mostly ~50
float reprs, where ``csv.writer`` took 57; queueing the dict instead would cost ~0.2 us) rather
than the thread: a Python thread cannot format in parallel with the event loop (the GIL), so
moving it only moves *when* the loop loses that time. In the tick it is at a fixed point, right
after the setpoint was sent, ~20 ms before the next deadline. In the thread it would land
wherever the thread runs, and after a disk stall the thread would format the whole backlog in
one GIL hold (up to the 5 ms switch interval): measured, 7 of 1451 ticks were more than 1 ms late
(max 6.7 ms) with thread-side formatting and 2 s stalls, against 1 (max 2.2 ms) formatting in the
tick. The thread runs little Python between its syscalls, which release the GIL.
"""

from __future__ import annotations

import csv
import math
import time
import weakref
from pathlib import Path
from types import SimpleNamespace

from flightctl.disk import DiskWriter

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
    "skipped_periods", "u_eq_fwd_rad", "u_eq_right_rad",
    "autopilot_roll_sp_rad", "autopilot_pitch_sp_rad", "autopilot_thrust", "autopilot_target_age_s",
    "target_vu_mps", "ref_vu_mps", "sigma_z", "u_z", "link_rtt_s", "link_delay_s", "hover_filter",
)


class FlightRecord:
    """Append-only CSV record; :meth:`write` takes a dict with (a subset of) :data:`COLUMNS`.

    ``writer``: the run's :class:`DiskWriter` (the record's file is one of its sinks, closed by
    :meth:`close`; the writer is closed by its owner); None makes one this record owns and closes.
    ``flush_interval_s``: the writer is woken at least this often of ``now_s`` (and on the first
    row), so rows reach the kernel (survive a kill -9) within it. The file is created here with
    ``O_EXCL`` (FileExistsError: one flight per file, never overwritten). ``view``: gets each row's
    text too (``view.put(tick, text, cells)``, a queue put: :class:`flightctl.viewer.hub.ViewHub`, which
    makes the Foxglove topics and ``flight.mcap`` from it on its own thread; in lockstep, inline).
    """

    def __init__(self, path: Path, flush_interval_s: float = 0.5, writer: DiskWriter | None = None, view=None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._own_writer = writer is None
        self.writer = DiskWriter(name="record-writer") if writer is None else writer
        try:
            self._sink = self.writer.open(self.path)
        except BaseException:
            if self._own_writer:
                self.writer.close()
            raise
        if self._own_writer:  # a record dropped without close() still ends its thread
            weakref.finalize(self, self.writer.close, 0)
        self._lines: list[str] = []
        # csv.writer into a list: the C writer's quoting, no StringIO to reset per row
        self._csv = csv.writer(SimpleNamespace(write=self._lines.append), lineterminator="\r\n")
        self._csv.writerow(COLUMNS)
        self._sink.write(self._lines.pop().encode("utf-8"))
        self._flush_interval_s = flush_interval_s
        self._last_flush_s = -math.inf
        self.rows = 0  # rows handed to the writer (``dropped_rows`` more were refused: queue full)
        self.ticks = 0  # rows formatted: the next row's ``tick`` on the viewer's topics
        self.view = view

    def write(self, row: dict, now_s: float) -> None:
        """Format ``row`` and queue it; never blocks (a full queue drops the row and counts it)."""
        text, cells = format_row([row.get(k, "") for k in COLUMNS], self._csv, self._lines)
        if self._sink.write(text.encode("utf-8")):
            self.rows += 1
        if self.view is not None:
            self.view.put(self.ticks, text, cells)
        self.ticks += 1
        if now_s - self._last_flush_s >= self._flush_interval_s:
            self._last_flush_s = now_s
            self.writer.wake()

    @property
    def dropped_rows(self) -> int:
        return self._sink.dropped

    def flush(self) -> None:
        """Ask the writer to write the queued rows now (returns at once)."""
        self.writer.wake()

    def close(self) -> None:
        """End the file; with a writer of its own, wait until every row is written and synced."""
        self._sink.close()
        if self._own_writer:
            self.writer.close()


def format_row(values: list, writer, lines: list[str]) -> tuple[str, list[str] | None]:
    """One CSV line (``\r\n`` ended) of ``values``, exactly as ``writer`` (a ``csv.writer`` into
    ``lines``) writes it, and its cells' text (what a CSV reader gives back; None where the writer
    wrote the line). Record values are numbers and plain words, which csv writes as ``str`` gives
    them (a float's repr, an int's digits), unquoted: joined with commas, in a third of the
    writer's time in a loop (20 against 57 us on the development VM, mostly the floats' reprs; 38
    against 47 in flight). A value the writer writes otherwise (None as empty, anything quoted: a
    comma, a quote, a line break) goes through the writer."""
    cells = list(map(str, values))
    text = ",".join(cells)
    if (text.count(",") != len(cells) - 1 or '"' in text or "\r" in text or "\n" in text or None in values
            or len(cells) < 2):  # (a lone empty cell is quoted)
        writer.writerow(values)
        return lines.pop(), None
    return text + "\r\n", cells


_EST = ("theta_rad", "a_mps2", "v_mps", "vd_mps")
AUTOPILOT_TARGET_FRESH_S = 0.1  # vehicle time: an ATTITUDE_TARGET older than this is not this tick's


def tick_row(t_s: float, wall_s: float, deadline_s: float, tm, mode: str, state: str, sent: bool, overruns: int,
             inp=None, out=None, latency_s: float | None = None, period_s: float | None = None,
             velocity_source: str = "", skipped_periods: int = 0, autopilot_flies: bool = False) -> dict:
    """One record row: the tick's timing, what the vehicle said (``tm``, ``inp``) and what the
    control loop did (``out``, a :class:`~flightctl.runtime.flight_control.TickOutput`).

    ``autopilot_flies``: the autopilot's own velocity loop has the vehicle (``--px4-velocity``):
    ``roll_sp_rad, pitch_sp_rad`` are then the attitude target *it* gave its attitude loop (its
    ATTITUDE_TARGET, when no older than ``AUTOPILOT_TARGET_FRESH_S``), so the record identifies
    the vehicle like any other (``flightctl identify``, ``flightctl tune``)."""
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
                   u_eq_fwd_rad=out.u_eq_fwd_rad, u_eq_right_rad=out.u_eq_right_rad,
                   target_vu_mps=out.vertical.target_vu_mps, ref_vu_mps=out.vertical.ref_vu_mps,
                   sigma_z=out.vertical.sigma, u_z=out.vertical.u,
                   **{f"est_fwd_{k}": v for k, v in zip(_EST, out.est_fwd)},
                   **{f"est_right_{k}": v for k, v in zip(_EST, out.est_right)})
    target = tm.autopilot_target
    if target is not None:
        age = tm.vehicle_time_s - target.time_boot_s
        row.update(autopilot_roll_sp_rad=target.roll_rad, autopilot_pitch_sp_rad=target.pitch_rad,
                   autopilot_thrust=target.thrust_norm, autopilot_target_age_s=f"{age:.3f}")
    if autopilot_flies:
        fresh = target is not None and tm.vehicle_time_s - target.time_boot_s <= AUTOPILOT_TARGET_FRESH_S
        row["roll_sp_rad"] = target.roll_rad if fresh else ""
        row["pitch_sp_rad"] = target.pitch_rad if fresh else ""
    return row
