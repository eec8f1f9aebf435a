"""SITL benchmark: speed as a multiple of real time and peak memory.

``run() -> dict`` (imported by scripts/bench.py); ``python scripts/bench_sitl.py`` prints JSON.

* ``physics_x_realtime``: in-process Vehicle (physics 400 Hz, control 200 Hz, sensors), hover.
* ``server_x_realtime``: the full SITL server at --speed max: physics + sensors + commander +
  all default MAVLink streams on both links (offboard and GCS), encoded and sent over UDP to
  sockets bound by this script.
* ``server_offboard_only_x_realtime``: the same with ``--no-gcs`` (the flightctl setup).
* ``lockstep_x_realtime``: a subprocess SITL in --lockstep with a pymavlink-codec client
  answering every 20 ms batch with one SET_ATTITUDE_TARGET (the flightctl runtime's pattern).
* ``closed_loop_*``: ``flightctl mission run steps --sitl --seed 3`` (the flightctl runtime and
  a SITL subprocess in lockstep, the flight record and tlog and flight.mcap written): simulated
  over wall time in the mission phase and over the whole flight (connect to landed), and the
  CPU seconds both processes spent per simulated second (of the fastest of five; the median and the
  slowest of the five beside it). Both sides poll briefly for each other's datagrams before they
  sleep (``sitl.runner.LOCKSTEP_SPIN_S``, ``flightctl.runtime.event_loop``).
* ``*_cpu``: the same divided by this process's CPU time (robust to other load on the box).
* ``peak_rss_mb``: peak resident memory of this process (the in-process parts).
"""

from __future__ import annotations

import json
import math
import os
import resource
import socket
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from sitl.client import LockstepClient  # noqa: E402
from sitl.runner import SitlProcess, free_udp_ports  # noqa: E402
from sitl.server import SitlOptions, SitlServer  # noqa: E402
from sitl.autopilot.vehicle import Vehicle  # noqa: E402


def bench_physics(sim_s: float = 30.0) -> dict:
    v = Vehicle.from_file(seed=0)
    v.arm()
    v.set_position_target((0.0, 0.0, -5.0), 0.0)
    t0, c0 = time.perf_counter(), time.process_time()
    v.run_for(sim_s)
    return {"wall": sim_s / (time.perf_counter() - t0), "cpu": sim_s / (time.process_time() - c0)}


def bench_server(sim_s: float = 60.0, gcs: bool = True) -> dict:
    ports = free_udp_ports(4)
    sinks = []
    for p in (ports[1], ports[3]):               # bound receivers, like connected clients
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", p))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
        sinks.append(s)
    opts = SitlOptions(speed=math.inf, bind_host="127.0.0.1", offboard_local_port=ports[0],
                       offboard_remote_port=ports[1], gcs_local_port=ports[2],
                       gcs_remote_port=ports[3] if gcs else None, duration_s=sim_s,
                       quiet=True, announce=False)
    server = SitlServer(opts)
    server.ap.run_for(1.0)
    server.ap.arm()
    server.ap.set_param("MIS_TAKEOFF_ALT", 5.0)
    server.ap.takeoff(None)
    t0, c0 = time.perf_counter(), time.process_time()
    server.run()
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    for s in sinks:
        s.close()
    d = server.drop_counters()
    return {"server_x_realtime": (sim_s - 1.0) / wall,
            "server_x_realtime_cpu": (sim_s - 1.0) / cpu,
            "server_tx_packets_per_sim_s": d["tx_packets"] / (sim_s - 1.0)}


def bench_lockstep(sim_s: float = 20.0) -> dict:
    with SitlProcess(speed="max", lockstep=True, gcs=False) as sitl, \
            LockstepClient(sitl.client_port, sitl.system_id) as c:
        c.wait_connected()
        c.run_for(0.2)
        t0 = time.perf_counter()
        ms0 = c.time_boot_ms
        n0 = c.batches
        c.run_for(sim_s)
        wall = time.perf_counter() - t0
        sim = (c.time_boot_ms - ms0) / 1000.0
        return {"lockstep_x_realtime": sim / wall,
                "lockstep_steps_per_s": (c.batches - n0) / wall}


def bench_closed_loop(repeats: int = 5) -> dict:
    """``repeats`` steps missions: the best (the least disturbed by the box) and the median and
    slowest, because on a shared virtual machine the same flight's speed varies by up to 2x from
    one run to the next."""
    import csv
    import subprocess
    import tempfile

    runs = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            subprocess.run([sys.executable, "-m", "flightctl", "mission", "run", "steps", "--sitl", "--seed", "3",
                            "--out", f"{tmp}/run", "--json"], check=True, capture_output=True, cwd=REPO)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            with open(f"{tmp}/run/flight.csv", newline="") as f:
                rows = list(csv.DictReader(f))
        mission = [r for r in rows if r["state"] == "mission"]

        def speed(rs):
            return ((float(rs[-1]["vehicle_time_s"]) - float(rs[0]["vehicle_time_s"]))
                    / (float(rs[-1]["wall_s"]) - float(rs[0]["wall_s"])))
        sim_s = float(rows[-1]["vehicle_time_s"]) - float(rows[0]["vehicle_time_s"])
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        runs.append({"mission": speed(mission), "flight": speed(rows), "cpu_s_per_sim_s": cpu / sim_s})
    best = max(runs, key=lambda r: r["mission"])
    missions = sorted(r["mission"] for r in runs)
    return {**best, "mission_median": missions[len(missions) // 2], "mission_slowest": missions[0]}


def run() -> dict:
    ph = bench_physics()
    out = {"sitl_physics_x_realtime": round(ph["wall"], 1),
           "sitl_physics_x_realtime_cpu": round(ph["cpu"], 1)}
    s = bench_server()
    out["sitl_server_x_realtime"] = round(s["server_x_realtime"], 1)
    out["sitl_server_x_realtime_cpu"] = round(s["server_x_realtime_cpu"], 1)
    out["sitl_server_tx_packets_per_sim_s"] = round(s["server_tx_packets_per_sim_s"], 1)
    s1 = bench_server(gcs=False)
    out["sitl_server_offboard_only_x_realtime"] = round(s1["server_x_realtime"], 1)
    out["sitl_server_offboard_only_x_realtime_cpu"] = round(s1["server_x_realtime_cpu"], 1)
    ls = bench_lockstep()
    out["sitl_lockstep_x_realtime"] = round(ls["lockstep_x_realtime"], 1)
    out["sitl_lockstep_steps_per_s"] = round(ls["lockstep_steps_per_s"], 1)
    cl = bench_closed_loop()
    out["closed_loop_mission_x_realtime"] = round(cl["mission"], 1)
    out["closed_loop_mission_x_realtime_median"] = round(cl["mission_median"], 1)
    out["closed_loop_mission_x_realtime_slowest"] = round(cl["mission_slowest"], 1)
    out["closed_loop_flight_x_realtime"] = round(cl["flight"], 1)
    out["closed_loop_cpu_s_per_sim_s"] = round(cl["cpu_s_per_sim_s"], 4)
    out["sitl_peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    out["sitl_target_x_realtime"] = 50.0
    # wall figures suffer when other jobs share the 2 cores; *_cpu divides by this process's
    # CPU time instead (what the SITL costs, independent of contention)
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
