#!/usr/bin/env python3
"""The 50 Hz runtime in real time: tick lateness and period jitter, drift, overruns, CPU,
with and without a busy CPU neighbour, and telemetry-to-setpoint latency.

Flies ``flightctl fly --clock wall`` against the SITL at 1x real time (not lockstep) for
``DURATION_S`` of mission after take-off, then reads the flight record. A second run adds a
process spinning on one core. Latency is also measured in lockstep, where each tick is
caused by one telemetry batch (batch terminator in -> setpoint out).

``slow_disk``: the idle flight again with every ``os.fsync``/``os.fdatasync`` of the flightctl
process taking 50 ms longer (a slow SD card), wrapped in from outside (``python -c`` wraps them,
then runs the CLI: no product code knows), beside the normal flight: nothing slow on the 50 Hz
path means the two are alike.

``BENCH_RUNTIME_S`` sets the mission length (default 60 s); ``BENCH_RUNTIME_CASES`` picks cases
(comma-separated names of the result's keys, e.g. ``realtime_idle,slow_disk``; default all).
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "scripts"))
import _benchlib as lib  # noqa: E402
DURATION_S = float(os.environ.get("BENCH_RUNTIME_S", "60"))
CASES = {c for c in os.environ.get("BENCH_RUNTIME_CASES", "").split(",") if c}
SLOW_SYNC_S = 0.050

# run the CLI with every fsync/fdatasync made slow, counting them (reported on stderr at exit)
_SLOW_DISK = """
import atexit, os, sys, time
delay_s, calls = float(os.environ["BENCH_SLOW_SYNC_S"]), [0]
def slowed(real):
    def call(fd):
        calls[0] += 1
        time.sleep(delay_s)
        return real(fd)
    return call
os.fsync = slowed(os.fsync)
if hasattr(os, "fdatasync"):
    os.fdatasync = slowed(os.fdatasync)
atexit.register(lambda: print(f"bench: slowed_syncs={calls[0]}", file=sys.stderr))
from flightctl.cli import app
app()
"""


def _spin(stop):
    while not stop.is_set():
        pass


def _fly(clock: str, speed: str, lockstep: bool, duration_s: float, busy: bool, realtime: int = 0,
         mqtt: str | None = None, slow_sync_s: float = 0.0) -> dict:
    from sitl.runner import SitlProcess

    stop = multiprocessing.Event()
    neighbour = multiprocessing.Process(target=_spin, args=(stop,), daemon=True) if busy else None
    if neighbour:
        neighbour.start()
    try:
        with SitlProcess(speed=speed, lockstep=lockstep, gcs=False, lockstep_timeout_s=1.0) as sitl, \
                tempfile.TemporaryDirectory() as tmp:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.monotonic()
            python = [sys.executable, "-c", _SLOW_DISK] if slow_sync_s else [sys.executable, "-m", "flightctl"]
            proc = subprocess.run(
                [*python, "fly", "--connect", f"udpin:127.0.0.1:{sitl.client_port}",
                 "--gains", str(REPO / "gains" / "sitl_hexa960.toml"), "--clock", clock, "--takeoff", "5",
                 "--velocity", "2,0", "--duration", str(duration_s), "--out", tmp, "--no-live",
                 "--realtime", str(realtime),
                 *(["--mqtt", mqtt, "--vehicle-id", "bench", "--telemetry-hz", "10"] if mqtt else [])],
                capture_output=True, text=True, cwd=REPO, timeout=duration_s * 3 + 120,
                env={**os.environ, "BENCH_SLOW_SYNC_S": str(slow_sync_s)})
            wall = time.monotonic() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            rows = list(csv.DictReader(open(Path(tmp) / "flight.csv")))
    finally:
        stop.set()
        if neighbour:
            neighbour.join(timeout=2)
    mission = [r for r in rows if r["state"] == "mission" and r["tick_period_s"]]
    lateness = np.array([float(r["tick_lateness_s"]) for r in mission]) * 1e3
    period = np.array([float(r["tick_period_s"]) for r in mission]) * 1e3
    latency = np.array([float(r["latency_s"]) for r in mission if r["latency_s"]]) * 1e3
    wall_t = np.array([float(r["wall_s"]) for r in mission])
    veh_t = np.array([float(r["vehicle_time_s"]) for r in rows if r["vehicle_time_s"]])
    all_wall = np.array([float(r["wall_s"]) for r in rows])
    cpu_s = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    # the loop's own cost: process CPU time over the mission (start-up imports excluded)
    cpu_mission = (float(mission[-1]["cpu_s"]) - float(mission[0]["cpu_s"])) / (wall_t[-1] - wall_t[0])
    rate = (len(wall_t) - 1) / (wall_t[-1] - wall_t[0]) if len(wall_t) > 1 else 0.0

    def pct(a):
        return {"p50": float(np.percentile(np.abs(a), 50)), "p99": float(np.percentile(np.abs(a), 99)),
                "max": float(np.max(np.abs(a)))} if a.size else {}

    slowed = [line.split("=", 1)[1] for line in proc.stderr.splitlines() if line.startswith("bench: slowed_syncs=")]
    return {
        "exit_code": proc.returncode, "mission_ticks": len(mission),
        **({"slowed_syncs": int(slowed[-1]) if slowed else None, "slow_sync_s": slow_sync_s} if slow_sync_s else {}),
        "tick_lateness_ms": pct(lateness), "period_jitter_ms": pct(period - 20.0),
        "rate_hz": rate, "drift_pct": (rate / 50.0 - 1.0) * 100.0,
        "overruns": int(mission[-1]["overruns"]) if mission else None,
        "latency_ms": pct(latency),
        "cpu_pct_of_one_core_in_flight": 100.0 * cpu_mission,
        "cpu_pct_of_one_core_whole_process": 100.0 * cpu_s / wall, "wall_s": wall,
        "speed_x_real_time": float((veh_t[-1] - veh_t[0]) / (all_wall[-1] - all_wall[0])) if veh_t.size > 1 else None,
    }


def _side_by_side(normal: dict, slow: dict) -> dict:
    """Tick lateness p50/p99 and period jitter p99 (ms) of the normal and the slow-disk flight."""
    def brief(r):
        return {"exit_code": r["exit_code"], "tick_lateness_p50_ms": r["tick_lateness_ms"].get("p50"),
                "tick_lateness_p99_ms": r["tick_lateness_ms"].get("p99"),
                "period_jitter_p99_ms": r["period_jitter_ms"].get("p99"), "overruns": r["overruns"]}
    name = f"fsync_plus_{SLOW_SYNC_S * 1e3:g}ms"
    return {"normal": brief(normal), name: {**brief(slow), "slowed_syncs": slow.get("slowed_syncs")},
            f"{name}_full": slow}  # the normal flight in full is realtime_idle


def run() -> dict:
    def wanted(name):
        return not CASES or name in CASES

    out = {"what": f"flightctl fly --clock wall at 50 Hz vs the SITL at 1x, {DURATION_S:g} s mission"}
    idle = None
    if wanted("realtime_idle") or wanted("slow_disk"):
        idle = out["realtime_idle"] = _fly("wall", "1", False, DURATION_S, busy=False)
    if wanted("slow_disk"):
        slow = _fly("wall", "1", False, DURATION_S, busy=False, slow_sync_s=SLOW_SYNC_S)
        out["slow_disk"] = _side_by_side(idle, slow)
    if wanted("realtime_idle_mqtt_telemetry") and shutil.which("mosquitto"):
        with lib.mosquitto() as (url, _pid):  # the same idle flight, publishing MQTT telemetry at 10 Hz to a local broker
            out["realtime_idle_mqtt_telemetry"] = _fly("wall", "1", False, DURATION_S, busy=False, mqtt=url)
    if wanted("realtime_busy_neighbour"):
        out["realtime_busy_neighbour"] = _fly("wall", "1", False, DURATION_S, busy=True)
    if wanted("realtime_busy_neighbour_sched_fifo"):
        out["realtime_busy_neighbour_sched_fifo"] = _fly("wall", "1", False, DURATION_S, busy=True, realtime=50)
    if wanted("lockstep_latency"):
        out["lockstep_latency"] = _fly("lockstep", "max", True, 20.0, busy=False)
    out["targets"] = ("p99 jitter < 0.3 ms, zero drift, < 5 % of one core, latency p99 < 2 ms; "
                      "slow_disk: the fsync_plus run like the normal one")
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
