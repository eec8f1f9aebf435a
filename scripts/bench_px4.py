"""Benchmark flightctl's runtime against the real PX4 SITL (SIH) at a speed factor above 1.

For each setting (streams trimmed at connect or not) one fresh PX4, one flight: take-off,
a 5 m/s north step, hover. Reported: PX4 start time, wall time of the flight, the rate PX4's
clock ran at, the control ticks' vehicle-time period (median, p99, fraction of skipped
periods), fresh velocity samples per tick, setpoint latency (telemetry arrival -> setpoint
sent), messages parsed per wall second, and the step's t90 / steady RMS.

    python scripts/bench_px4.py            # prints JSON; run() returns the dict
"""

from __future__ import annotations

import csv
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

INSTANCE = int(os.environ.get("FLIGHTCTL_PX4_INSTANCE", "5"))
SPEED = float(os.environ.get("FLIGHTCTL_PX4_SPEED", "5"))


def _flight(trim: bool, out: Path) -> dict:
    from flightctl.gains import load_gains
    from flightctl.mission import mission_from_dict
    from flightctl.px4.sitl import Px4Sitl
    from flightctl.run_metrics import flight_metrics
    from flightctl.runs import fly
    from flightctl.runtime.app import FlyOptions
    from flightctl.runtime.flight_control import Limits

    gains = load_gains(REPO / "gains" / "px4_sih_hex.toml")
    mission = mission_from_dict({"name": "bench", "segment": [
        {"kind": "velocity", "duration_s": 8.0, "velocity_ned_mps": [5.0, 0.0]}, {"kind": "hold", "duration_s": 4.0}]})
    t0 = time.monotonic()
    with Px4Sitl(instance=INSTANCE, speed_factor=SPEED, run_dir=out / "px4") as px4:
        t_start = time.monotonic() - t0
        opts = FlyOptions(url=px4.offboard_url, takeoff_alt_m=5.0, clock="vehicle", record_dir=out, land_at_end=False,
                          trim_streams=trim, limits=Limits(max_tilt_rad=gains.ismc.u_max_rad))
        t1 = time.monotonic()
        flown = fly(opts, gains, mission)
        t_fly = time.monotonic() - t1
    rows = [r for r in csv.DictReader(open(out / "flight.csv")) if r["state"] == "mission" and r["sent"] == "1"]
    t = np.array([float(r["t_s"]) for r in rows])
    w = np.array([float(r["wall_s"]) for r in rows])
    dt = np.diff(t)
    lat = np.array([float(r["latency_s"]) for r in rows if r["latency_s"]])
    m = flight_metrics(out / "flight.csv")
    return {
        "trim_streams": trim, "exit_code": flown["exit_code"], "px4_start_s": round(t_start, 2), "flight_wall_s": round(t_fly, 2),
        "px4_clock_rate_x": round(float((t[-1] - t[0]) / (w[-1] - w[0])), 2),
        "tick_period_median_ms": round(float(np.median(dt)) * 1e3, 1),
        "tick_period_p99_ms": round(float(np.percentile(dt, 99)) * 1e3, 1),
        "skipped_period_fraction": round(float(np.mean(dt > 1.5 * gains.dt_s)), 3),
        "velocity_fresh_fraction": round(float(np.mean([int(r["velocity_fresh"]) for r in rows])), 3),
        "latency_p50_ms": round(float(np.median(lat)) * 1e3, 3), "latency_p99_ms": round(float(np.percentile(lat, 99)) * 1e3, 3),
        "rx_messages_per_wall_s": round(flown["link"]["rx_messages"] / t_fly, 0),
        "step_t90_s": round(m["steps"][0]["t90_s"], 2), "step_steady_rms_mps": round(m["steps"][0]["steady_rms_mps"], 3),
        "load_avg_1min": os.getloadavg()[0],
    }


def run() -> dict:
    from flightctl.px4.sitl import locate

    source, why = locate()
    if source is None:
        return {"skipped": why}
    with tempfile.TemporaryDirectory(prefix="bench_px4.") as tmp:
        results = [_flight(trim, Path(tmp) / f"trim{int(trim)}") for trim in (True, False)]
    return {"speed_factor": SPEED, "instance": INSTANCE, "source": source.describe(), "cpus": os.cpu_count(),
            "flights": results}


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
