#!/usr/bin/env python3
"""The 50 Hz runtime in real time: tick lateness and period jitter, drift, overruns, CPU,
with and without a busy CPU neighbour, and telemetry-to-setpoint latency.

Flies ``flightctl fly --clock wall`` against the SITL at 1x real time (not lockstep) for
``DURATION_S`` of mission after take-off, then reads the flight record. A second run adds a
process spinning on one core. Latency is also measured in lockstep, where each tick is
caused by one telemetry batch (batch terminator in -> setpoint out).
"""

from __future__ import annotations

import contextlib
import csv
import getpass
import json
import multiprocessing
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
DURATION_S = float(os.environ.get("BENCH_RUNTIME_S", "60"))


def _spin(stop):
    while not stop.is_set():
        pass


@contextlib.contextmanager
def _mosquitto():
    """A throwaway broker on a free port (anonymous, loopback): the URL to publish to."""
    with tempfile.TemporaryDirectory() as tmp:
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        conf = Path(tmp) / "mosquitto.conf"
        conf.write_text(f"user {getpass.getuser()}\nlistener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
        proc = subprocess.Popen(["mosquitto", "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            for _ in range(100):
                try:
                    socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                    break
                except OSError:
                    time.sleep(0.05)
            yield f"mqtt://127.0.0.1:{port}"
        finally:
            proc.terminate()
            proc.wait(5)


def _fly(clock: str, speed: str, lockstep: bool, duration_s: float, busy: bool, realtime: int = 0,
         mqtt: str | None = None) -> dict:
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
            proc = subprocess.run(
                [sys.executable, "-m", "flightctl", "fly", "--connect", f"udpin:127.0.0.1:{sitl.client_port}",
                 "--gains", str(REPO / "gains" / "sitl_hexa960.toml"), "--clock", clock, "--takeoff", "5",
                 "--velocity", "2,0", "--duration", str(duration_s), "--out", tmp, "--no-live",
                 "--realtime", str(realtime),
                 *(["--mqtt", mqtt, "--vehicle-id", "bench", "--telemetry-hz", "10"] if mqtt else [])],
                capture_output=True, text=True, cwd=REPO, timeout=duration_s * 3 + 120)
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

    return {
        "exit_code": proc.returncode, "mission_ticks": len(mission),
        "tick_lateness_ms": pct(lateness), "period_jitter_ms": pct(period - 20.0),
        "rate_hz": rate, "drift_pct": (rate / 50.0 - 1.0) * 100.0,
        "overruns": int(mission[-1]["overruns"]) if mission else None,
        "latency_ms": pct(latency),
        "cpu_pct_of_one_core_in_flight": 100.0 * cpu_mission,
        "cpu_pct_of_one_core_whole_process": 100.0 * cpu_s / wall, "wall_s": wall,
        "speed_x_real_time": float((veh_t[-1] - veh_t[0]) / (all_wall[-1] - all_wall[0])) if veh_t.size > 1 else None,
    }


def run() -> dict:
    mqtt = {}
    if shutil.which("mosquitto"):
        with _mosquitto() as url:  # the same idle flight, publishing MQTT telemetry at 10 Hz to a local broker
            mqtt = {"realtime_idle_mqtt_telemetry": _fly("wall", "1", False, DURATION_S, busy=False, mqtt=url)}
    return {
        "what": f"flightctl fly --clock wall at 50 Hz vs the SITL at 1x, {DURATION_S:g} s mission",
        "realtime_idle": _fly("wall", "1", False, DURATION_S, busy=False),
        **mqtt,
        "realtime_busy_neighbour": _fly("wall", "1", False, DURATION_S, busy=True),
        "realtime_busy_neighbour_sched_fifo": _fly("wall", "1", False, DURATION_S, busy=True, realtime=50),
        "lockstep_latency": _fly("lockstep", "max", True, 20.0, busy=False),
        "targets": "p99 jitter < 0.3 ms, zero drift, < 5 % of one core, latency p99 < 2 ms",
    }


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
