#!/usr/bin/env python3
"""A fleet on one broker: one real flight with ``--mqtt`` beside 0, 99 and 999 simulated companions.

Each run starts a fresh mosquitto, the simulated fleet (``sitl/fleet_load.py``: telemetry-only
vehicles at 10 Hz from one process, its achieved rate measured), then one real flight,
``flightctl fly --clock wall --mqtt`` against the SITL at 1x for ``BENCH_FLEET_S`` of mission
(default 40 s), publishing its own telemetry at 10 Hz. Halfway through the mission
``flightctl watch --json --for 2`` lists the fleet (its wall time and how many it listed, fresh).
Measured: the real loop's tick lateness (p50/p99 over the mission), the broker's CPU over the
mission (% of one core, from /proc), end-to-end telemetry latency (``t_unix_s`` in the message to
its arrival at a subscriber on the same machine, for the real vehicle and 10 simulated ones), and
the generator's achieved publish rate.

The runs alternate (``BENCH_FLEET_SIZES``, default ``0,99,0,999``, repeated ``BENCH_FLEET_REPEATS``
times, default 1), so each fleet run has a baseline run beside it; each waits for a quiet machine
(1-minute load < ``BENCH_MAX_LOAD``, 0.7). The broker, the generator and the watcher run on the
same machine as the flight here; on a deployment they run elsewhere than the companion, which the
two settings below stand in for.
``BENCH_FLEET_REALTIME`` (default 0) gives the real loop SCHED_FIFO at that priority.
``BENCH_FLEET_NEIGHBOURS`` (default ``idle``) runs what on a deployment are other computers at
SCHED_IDLE: the simulated fleet (a thousand companions), the broker (a ground server) and the
watcher (an operator's laptop). They get the CPU the flight and its SITL leave (the generator's
achieved rate, the broker's CPU, the latencies and the watcher's time say whether that was
enough); ``fleet`` puts only the simulated fleet there (the broker and the watcher compete with
the flight as equals), ``normal`` none of them. ``BENCH_FLEET_PIN`` (default 1, on a machine with
2 cores or more) gives those neighbours and the SITL (the autopilot's own processor) the last core
and the flight the others, as a companion computer has them (what reaches the flight from the
fleet is its own telemetry's trip to the broker); 0 lets them all share every core. The lateness
is also split into the ticks during the ``watch`` (it parses the whole fleet's traffic for ~3 s)
and the others.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _benchlib as lib  # noqa: E402

DURATION_S = float(os.environ.get("BENCH_FLEET_S", "40"))
SIZES = [int(x) for x in os.environ.get("BENCH_FLEET_SIZES", "0,99,0,999").split(",") if x.strip()]
REPEATS = int(os.environ.get("BENCH_FLEET_REPEATS", "1"))
REALTIME = int(os.environ.get("BENCH_FLEET_REALTIME", "0"))
# what stands for other computers: "idle" runs the simulated fleet, the broker and the watcher at
# SCHED_IDLE (only the CPU the flight and its SITL leave), "fleet" only the simulated fleet, "normal" none
NEIGHBOURS = os.environ.get("BENCH_FLEET_NEIGHBOURS", "idle")
if NEIGHBOURS not in ("idle", "fleet", "normal"):
    sys.exit(f"bench fleet: BENCH_FLEET_NEIGHBOURS must be idle, fleet or normal, not {NEIGHBOURS!r}")
FLEET_IDLE = NEIGHBOURS in ("idle", "fleet")
OTHERS_IDLE = NEIGHBOURS == "idle"  # the broker and the watcher
# the neighbours' cores (the SITL's too) and the flight's: apart, or None (every core for all)
_CPUS = sorted(os.sched_getaffinity(0))
PIN = os.environ.get("BENCH_FLEET_PIN", "1") != "0" and len(_CPUS) >= 2
NEIGHBOUR_CPUS = {_CPUS[-1]} if PIN else None
FLIGHT_CPUS = set(_CPUS[:-1]) if PIN else None
WATCH_FOR_S = 2.0
SAMPLED_SIM = 10


class _LatencyProbe:
    """A paho subscriber on the real vehicle's and a few simulated vehicles' telemetry: arrival minus
    the message's own t_unix_s (one clock: the same machine)."""

    def __init__(self, url: str, ids: list[str]):
        import paho.mqtt.client as paho
        from urllib.parse import urlsplit

        u = urlsplit(url)
        self.lat: dict[str, list[float]] = {"real": [], "sim": []}
        self.counts: dict[str, int] = {}
        self.recording = False
        self._lock = threading.Lock()
        self.client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"bench-probe-{os.getpid()}")
        self.client.on_connect = lambda c, *a: c.subscribe([(f"flightctl/{i}/telemetry", 0) for i in ids])
        self.client.on_message = self._on_message
        self.client.connect(u.hostname, u.port)
        self.client.loop_start()

    def _on_message(self, client, userdata, msg) -> None:
        now = time.time()
        if not self.recording:
            return
        try:
            doc = json.loads(msg.payload)
        except ValueError:
            return
        vid = msg.topic.split("/")[1]
        with self._lock:
            self.lat["real" if vid == "real" else "sim"].append((now - doc["t_unix_s"]) * 1e3)
            self.counts[vid] = self.counts.get(vid, 0) + 1

    def close(self) -> dict:
        self.client.loop_stop()
        self.client.disconnect()
        return {k: lib.pct(v) for k, v in self.lat.items()}


def _watch(url: str) -> dict:
    t0 = time.monotonic()
    r = subprocess.run(lib.at_idle_priority([sys.executable, "-m", "flightctl", "watch", "--mqtt", url, "--json",
                                             "--for", str(WATCH_FOR_S)], OTHERS_IDLE),
                       capture_output=True, text=True, cwd=lib.REPO, timeout=120)
    wall = time.monotonic() - t0
    if r.returncode != 0:
        return {"exit_code": r.returncode, "stderr": r.stderr[-500:], "wall_s": wall}
    doc = json.loads(r.stdout)
    return {"exit_code": 0, "wall_s": wall, "listen_window_s": WATCH_FOR_S, "listed": doc["total"],
            "fresh": doc["total"] - doc["stale"], "messages": doc["messages"], "by_state": doc["by_state"],
            "real_listed": any(v["vehicle_id"] == "real" and not v["stale"] for v in doc["vehicles"])}


def _run(n: int) -> dict:
    from sitl.fleet_load import FleetLoad

    load = lib.wait_quiet()
    # the broker, the fleet, the SITL, the probe and the watcher (a child of this thread) on the
    # neighbours' core, the flight alone on the others
    with lib.on_cpus(NEIGHBOUR_CPUS), lib.mosquitto(idle=OTHERS_IDLE) as (url, broker_pid):
        fleet = FleetLoad(url, n, 10.0, clients=2, idle=FLEET_IDLE).start() if n else None
        probe = _LatencyProbe(url, ["real"] + [f"sim-{i:04d}" for i in range(min(n, SAMPLED_SIM))])
        extra = ["--mqtt", url, "--vehicle-id", "real", "--telemetry-hz", "10"]
        if REALTIME:
            extra += ["--realtime", str(REALTIME)]
        flight = lib.WallFlight(DURATION_S, *extra, flight_cpus=FLIGHT_CPUS)
        try:
            t_mission = flight.wait_for_mission()
            probe.recording = True
            cpu0, t0 = lib.cpu_s(broker_pid), time.monotonic()
            time.sleep(max(0.0, t_mission + DURATION_S / 2 - time.monotonic()))
            w0 = time.monotonic()
            watch = _watch(url)
            window = (w0, time.monotonic())
            time.sleep(max(0.0, t_mission + 0.9 * DURATION_S - time.monotonic()))
            cpu1, t1 = lib.cpu_s(broker_pid), time.monotonic()
            probe.recording = False
        finally:
            result = flight.finish(locals().get("window"))
            latency = probe.close()
            generated = fleet.stop() if fleet else None
    return {"fleet": n, "load_at_start": load, **result, "watch": watch,
            "broker_cpu_pct_of_one_core": 100.0 * (cpu1 - cpu0) / (t1 - t0), "e2e_latency_ms": latency,
            "probe_counts": probe.counts, "generator": generated}


def run() -> dict:
    runs = []
    for rep in range(REPEATS):
        for n in SIZES:
            print(f"bench fleet: repeat {rep + 1}/{REPEATS}, {n} simulated vehicles", file=sys.stderr, flush=True)
            runs.append(_run(n))
    out: dict = {"what": f"one real flight (--clock wall, SITL 1x, {DURATION_S:g} s mission, MQTT telemetry 10 Hz) "
                         f"beside N simulated companions at 10 Hz on one mosquitto; sizes {SIZES} x {REPEATS}",
                 "neighbours": NEIGHBOURS,
                 "cpus": {"neighbours": sorted(NEIGHBOUR_CPUS), "flight": sorted(FLIGHT_CPUS)} if PIN else "shared",
                 "at_sched_idle": [w for w, on in (("fleet", FLEET_IDLE), ("broker", OTHERS_IDLE),
                                                   ("watch", OTHERS_IDLE)) if on],
                 "loop_realtime_priority": REALTIME,
                 "targets": "1000 listed by watch --json within its window + 2 s; the real loop's p99 within 0.3 ms "
                            "of the run without the fleet"}
    for n in sorted(set(SIZES)):
        mine = [r for r in runs if r["fleet"] == n]
        out[f"fleet_{n}"] = [{
            "load_at_start": round(r["load_at_start"], 2), "exit_code": r["exit_code"],
            "tick_lateness_ms": r["tick_lateness_ms"], "overruns": r["overruns"],
            # the watcher parses the whole fleet's traffic for ~3 s on these same 2 cores: the ticks
            # during it and the others apart
            "tick_lateness_ms_during_watch": r.get("tick_lateness_ms_inside_window"),
            "tick_lateness_ms_without_watch": r.get("tick_lateness_ms_outside_window"),
            "broker_cpu_pct_of_one_core": round(r["broker_cpu_pct_of_one_core"], 1),
            "e2e_latency_ms": r["e2e_latency_ms"], "watch": r["watch"],
            "generator": r["generator"], "mqtt_dropped": (r.get("mqtt") or {}).get("telemetry_dropped"),
        } for r in mine]
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
