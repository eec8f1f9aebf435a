#!/usr/bin/env python3
"""A fleet of telemetry-only simulated vehicles on an MQTT broker: what ``flightctl watch`` and a
broker see of N flightctl companions, without N flights.

Each vehicle ``sim-0000`` ... publishes what a flightctl companion publishes (docs/mqtt.md): a
retained ``status`` (online, version, gains, controller) once, ``telemetry`` at ``--hz`` (the
fields of :func:`flightctl.service.live.telemetry`, with ``t_unix_s`` the moment it is handed to
the client, for end-to-end latency), and a retained ``offline`` status at the end.

One process, one paho-mqtt client per ``--clients`` (each with its own network thread), the
vehicles spread over them; publishing is paced on absolute deadlines in slots of 10 ms, each slot
publishing its share of the vehicles, so the rate is even rather than a burst every 100 ms. The
payload is a pre-built template with a few fields formatted in. It reports the rate it really
achieved (and how far it fell behind its deadlines): on a small machine beside a broker and a
flight, ten thousand messages a second is near what one Python process can publish.

Usage: python -m sitl.fleet_load --mqtt mqtt://127.0.0.1:1883 --vehicles 999 --hz 10 --seconds 60 [--idle] [--json]
As a library: ``FleetLoad(url, vehicles, hz).start()`` ... ``.stop() -> dict``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from urllib.parse import urlsplit

SLOT_S = 0.010  # publishing slots: each publishes 1/10 of a 10 Hz fleet's vehicles
STATES = ("mission", "mission", "mission", "waiting", "hover")  # a mixed fleet (watch filters by state)


def _telemetry_template(vid: str, state: str) -> str:
    # flightctl.service.live.telemetry's fields; {seq} {t} {vn} filled per message
    return ('{"vehicle_id":"' + vid + '","seq":%d,"t_unix_s":%.6f,"t_s":%.2f,"state":"' + state + '",'
            '"mode":"OFFBOARD","armed":true,"controller":"rmismc","vn_mps":%.3f,"ve_mps":0.0,"z_m":-5.0,'
            '"target_vn_mps":2.0,"target_ve_mps":0.0,"tilt_rad":0.05,'
            '"loop":{"ticks":%d,"overruns":0,"lateness_p99_ms":0.2},'
            '"mqtt":{"telemetry_dropped":0,"commands":0,"refused":0,"reconnects":0},"simulated":true}')


class FleetLoad:
    """``vehicles`` simulated companions publishing telemetry at ``hz`` to ``url`` (mqtt://[USER:PASS@]HOST:PORT)."""

    def __init__(self, url: str, vehicles: int, hz: float = 10.0, clients: int = 2, prefix: str = "sim",
                 idle: bool = False):
        """``idle``: run the publishing and the clients' network threads at SCHED_IDLE, so that on a
        machine shared with a flight the fleet (which stands for other computers) takes only the CPU
        the flight leaves; :meth:`result` says whether it still published its rate."""
        self.url = urlsplit(url)
        self.idle = idle
        self.vehicles = [f"{prefix}-{i:04d}" for i in range(vehicles)]
        self.hz = hz
        self.n_clients = max(1, min(clients, vehicles or 1))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._clients: list = []
        self.published = 0
        self.errors = 0
        self.max_behind_s = 0.0
        self.t_start = self.t_end = 0.0

    def _client(self, n: int):
        import paho.mqtt.client as paho

        c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"fleet-load-{os.getpid()}-{n}")
        if self.url.username:
            c.username_pw_set(self.url.username, self.url.password)
        c.max_queued_messages_set(0)
        c.max_inflight_messages_set(1000)
        c.connect(self.url.hostname, self.url.port or 1883, keepalive=30)
        c.loop_start()
        return c

    def start(self) -> "FleetLoad":
        """Connect the clients, publish every vehicle's online status and start publishing telemetry
        (returns once the statuses are handed to the clients; OSError if the broker is not there)."""
        ready = threading.Event()
        failed: list[BaseException] = []

        def run() -> None:
            try:
                if self.idle:  # this thread and the clients' network threads it starts (they inherit it)
                    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # Linux; lowering needs no privilege
                self._connect()
            except BaseException as exc:  # noqa: BLE001 - handed to start()'s caller
                failed.append(exc)
                return
            finally:
                ready.set()
            self._run()

        self._thread = threading.Thread(target=run, name="fleet-load", daemon=True)
        self._thread.start()
        ready.wait()
        if failed:
            raise failed[0]
        return self

    def _connect(self) -> None:
        self._clients = [self._client(n) for n in range(self.n_clients)]
        for i, vid in enumerate(self.vehicles):  # the retained online status, as a companion's connect does
            self._clients[i % self.n_clients].publish(
                f"flightctl/{vid}/status", json.dumps({"vehicle_id": vid, "online": True, "version": "sim",
                                                       "controller": "rmismc", "gains": "sim", "commands": "authenticated",
                                                       "t_unix_s": time.time(), "simulated": True}), qos=1, retain=True)

    def _run(self) -> None:
        period_s = 1.0 / self.hz
        slots = max(1, round(period_s / SLOT_S))
        groups = [[(self._clients[i % self.n_clients], f"flightctl/{vid}/telemetry",
                    _telemetry_template(vid, STATES[i % len(STATES)]))
                   for i, vid in enumerate(self.vehicles) if i % slots == s] for s in range(slots)]
        self.t_start = t0 = time.monotonic()
        k = 0
        seq = 0
        while not self._stop.is_set():
            deadline = t0 + k * period_s / slots
            wait = deadline - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                self.max_behind_s = max(self.max_behind_s, -wait)
            group = groups[k % slots]
            if k % slots == 0:
                seq += 1
            now_unix = time.time()
            t_s = k * period_s / slots
            for client, topic, template in group:
                info = client.publish(topic, template % (seq, now_unix, t_s, 2.0 + 0.01 * (seq % 7), seq * 5), qos=0)
                if info.rc:
                    self.errors += 1
                else:
                    self.published += 1
            k += 1
        self.t_end = time.monotonic()

    def stop(self) -> dict:
        """End the fleet (a retained offline status each) and say what it achieved."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        for i, vid in enumerate(self.vehicles):
            self._clients[i % self.n_clients].publish(f"flightctl/{vid}/status", json.dumps(
                {"vehicle_id": vid, "online": False, "t_unix_s": time.time()}), qos=1, retain=True)
        for c in self._clients:
            c.loop_stop()
            c.disconnect()
        return self.result()

    def result(self) -> dict:
        span = (self.t_end or time.monotonic()) - self.t_start
        asked = len(self.vehicles) * self.hz
        achieved = self.published / span if span > 0 else 0.0
        return {"vehicles": len(self.vehicles), "hz": self.hz, "clients": self.n_clients, "idle": self.idle, "seconds": span,
                "published": self.published, "errors": self.errors, "asked_msgs_per_s": asked,
                "achieved_msgs_per_s": achieved, "achieved_fraction": achieved / asked if asked else None,
                "max_behind_deadline_s": self.max_behind_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mqtt", required=True)
    ap.add_argument("--vehicles", type=int, default=99)
    ap.add_argument("--hz", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--clients", type=int, default=2)
    ap.add_argument("--idle", action="store_true", help="publish at SCHED_IDLE (only the CPU others leave)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    load = FleetLoad(args.mqtt, args.vehicles, args.hz, args.clients, idle=args.idle).start()
    try:
        time.sleep(args.seconds)
    except KeyboardInterrupt:
        pass
    result = load.stop()
    print(json.dumps(result, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
