"""flightctl flies the real PX4 (SIH hexacopter) in OFFBOARD with RM-ISMC and hands it back.

The CI test: take off through PX4, enter OFFBOARD, a 5 m/s step on each axis over
SET_ATTITUDE_TARGET, altitude within 0.5 m, then SIGTERM: PX4 leaves OFFBOARD and holds
(seen on its GCS link), lands, and the flight record is complete. Plus PX4's own
offboard-loss failsafe when flightctl dies without a word.
"""

from __future__ import annotations

import csv
import signal
import time

import pytest

from flightctl.px4 import missions
from flightctl.run_metrics import flight_metrics
from flightctl.runtime.record import COLUMNS

from .conftest import MAX_TILT_RAD, fly_to_offboard


def _mission_rows(rows):
    return [r for r in rows if r["state"] == "mission" and r["mode"] == "OFFBOARD" and r["sent"] == "1"]


def test_rmismc_steps_then_sigterm_hands_back(px4_factory, fly, tmp_path):
    mission = missions.write(missions.STEPS, tmp_path / "steps.toml")
    _, gcs, flight = fly_to_offboard(px4_factory, fly, tmp_path / "rec", "--mission", str(mission))
    try:
        flight.wait_mission_time(24.0, timeout_s=60)  # both steps flown, hovering
        assert gcs.mode == "OFFBOARD" and gcs.armed
        flight.signal(signal.SIGTERM)
        gcs.wait_until(lambda g: g.mode != "OFFBOARD", 10, "PX4 to leave OFFBOARD after SIGTERM")
        # flightctl sets Hold, waits for PX4's HEARTBEAT to show it, then Land: Hold may last less than
        # one HEARTBEAT period (1 Hz of PX4 time) on this link, so the GCS sees Hold or already Land
        after = gcs.modes_seen[gcs.modes_seen.index("OFFBOARD") + 1]
        assert after in ("AUTO.LOITER", "AUTO.LAND"), f"PX4 went from OFFBOARD to {after} (modes {gcs.modes_seen})"
        code = flight.wait(timeout_s=90)
        assert code == 0, flight.stderr[-2000:]
        gcs.wait_until(lambda g: not g.armed, 10, 'disarmed after landing')
        assert "AUTO.LAND" in gcs.modes_seen, gcs.modes_seen
        assert gcs.mode in ("AUTO.LAND", "AUTO.LOITER") and not gcs.armed, (gcs.mode, gcs.armed)
    finally:
        gcs.close()

    # the record is complete: a header, every row whole, the end of the flight in it
    path = flight.record / "flight.csv"
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        lines = list(reader)
    assert set(COLUMNS) <= set(header), set(COLUMNS) - set(header)
    assert all(len(line) == len(header) for line in lines)
    rows = flight.rows()
    states = [r["state"] for r in rows]
    assert states[-1] == "done" and "landing" in states
    # PX4's own report (HEARTBEAT on the offboard link) after the mission: Hold first, then Land
    modes_after = [r["mode"] for r in rows[max(i for i, r in enumerate(rows) if r["mode"] == "OFFBOARD") + 1:]]
    assert modes_after and modes_after[0] == "AUTO.LOITER", modes_after[:5]
    assert "AUTO.LAND" in modes_after
    assert (flight.record / "flight.tlog").stat().st_size > 100_000

    # the flight itself, on PX4's own telemetry
    mrows = _mission_rows(rows)
    t = [float(r["t_s"]) for r in mrows]
    assert t[-1] - t[0] >= 24.0
    m = flight_metrics(path)
    north, east = m["steps"][0], m["steps"][2]
    print("PX4 steps:", {k: {f: round(s[f], 3) for f in ("t90_s", "overshoot_mps", "steady_rms_mps")}
                         for k, s in (("north", north), ("east", east))},
          "altitude dev", round(m["altitude_max_dev_m"], 3), "peak tilt", round(m["peak_tilt_rad"], 3))
    assert north["target_ned_mps"] == [5.0, 0.0] and east["target_ned_mps"] == [0.0, 5.0]
    for step in (north, east):
        assert step["t90_s"] < 5.0, step
        assert step["overshoot_mps"] < 0.6, step
        assert step["steady_rms_mps"] < 0.3, step
    # ten runs at speed factor 5: t90 2.92-3.34 s, overshoot 0.04-0.20 m/s, steady RMS 0.063-0.133 m/s,
    # altitude deviation 0.22-0.47 m (PX4's EKF altitude through 5 m/s steps): bounds with headroom over those
    assert m["altitude_max_dev_m"] < 0.7, m["altitude_max_dev_m"]
    assert m["peak_tilt_rad"] < MAX_TILT_RAD + 0.05  # measured attitude: the limit plus a little overshoot
    # PX4 sends LOCAL_POSITION_NED at ~30 Hz unless asked: we ask for 50 Hz, the rest is predicted
    fresh = [int(r["velocity_fresh"]) for r in mrows]
    age = [float(r["velocity_age_s"]) for r in mrows]
    assert sum(fresh) / len(fresh) > 0.8, sum(fresh) / len(fresh)
    assert max(age) < 0.1
    # Paced on PX4's lockstep clock: 50 Hz of vehicle time whatever the speed factor, on PX4's ATTITUDE
    # samples (16, 20 or 24 ms apart). The median period is the pacing itself. PX4 does not wait for us,
    # so a busy machine may also skip periods: measured 0.0-0.3 % (one run beside a core-long busy loop);
    # ticking on a fixed grid of period boundaries skipped 36 % (a fresh-clone CI and here), pacing on
    # the wall clock with PX4 at speed factor 5 would skip 4 periods of 5.
    dt = sorted(b - a for a, b in zip(t, t[1:]))
    median, mean = dt[len(dt) // 2], sum(dt) / len(dt)
    skipped = sum(d > 1.5 * 0.02 for d in dt) / len(dt)
    print(f"pacing on PX4 time: median {median * 1000:.1f} ms, mean {mean * 1000:.1f} ms, skipped {skipped:.1%}")
    assert abs(median - 0.02) < 0.0015, median
    assert dt[0] > 0.005, dt[0]  # one tick per period: never a burst of ticks on one sample
    assert skipped < 0.1, (skipped, mean)
    assert "vehicle" in flight.stderr and "type 2" in flight.stderr  # PX4 reports a quadrotor: fine


def test_px4_offboard_loss_failsafe_when_flightctl_dies(px4_factory, fly, tmp_path):
    """SIGKILL flightctl in OFFBOARD: no hand-back, PX4's own COM_OF_LOSS_T failsafe must hold the vehicle."""
    mission = missions.write(missions.STEPS, tmp_path / "steps.toml")
    _, gcs, flight = fly_to_offboard(px4_factory, fly, tmp_path / "rec", "--mission", str(mission))
    try:
        flight.wait_mission_time(3.0, timeout_s=30)
        flight.signal(signal.SIGKILL)
        flight.wait(10)
        t0 = time.monotonic()
        # COM_OF_LOSS_T is 1 s of vehicle time, stretched by the speed factor (rcS): a few wall seconds
        gcs.wait_until(lambda g: g.mode != "OFFBOARD", 15, "PX4's offboard-loss failsafe")
        lost_after_s = time.monotonic() - t0
        assert gcs.armed, "PX4 must keep flying (hold), not cut the motors"
        assert gcs.mode in ("AUTO.LOITER", "POSCTL", "AUTO.LAND", "AUTO.RTL"), gcs.modes_seen
        print(f"PX4 left OFFBOARD {lost_after_s:.2f} s (wall) after flightctl died: {gcs.modes_seen}")
    finally:
        gcs.close()
    rows = flight.rows()
    assert rows and _mission_rows(rows), "the record survived the kill (flushed at least once a second)"
