"""The simulated fleet (sitl/fleet_load.py) on a real mosquitto: every vehicle's telemetry arrives,
and with ``idle`` its publishing and its clients' network threads run at SCHED_IDLE (the fleet
bench's default: the fleet stands for other computers, it must not take the flight's CPU)."""

from __future__ import annotations

import json
import os
import threading
import time

import pytest

from sitl.fleet_load import FleetLoad

VEHICLES = 20


def _heard_every_vehicle(broker, load_kwargs) -> tuple[FleetLoad, dict]:
    """Start the fleet, wait until each vehicle was heard three times, stop it."""
    import paho.mqtt.client as paho
    from urllib.parse import urlsplit

    counts: dict[str, int] = {}
    lock = threading.Lock()
    u = urlsplit(broker.url("watcher"))
    sub = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"fleet-load-test-{os.getpid()}")
    sub.username_pw_set(u.username, u.password)
    subscribed = threading.Event()
    sub.on_connect = lambda c, *a: (c.subscribe("flightctl/+/telemetry"), subscribed.set())

    def on_message(client, userdata, msg):
        vid = json.loads(msg.payload)["vehicle_id"]
        with lock:
            counts[vid] = counts.get(vid, 0) + 1

    sub.on_message = on_message
    sub.connect(u.hostname, u.port)
    sub.loop_start()
    try:
        assert subscribed.wait(10)
        load = FleetLoad(broker.url("ops"), VEHICLES, 10.0, clients=2, **load_kwargs).start()
        t_end = time.monotonic() + 20  # a bound for a loaded machine; at 10 Hz it takes ~0.3 s
        while time.monotonic() < t_end:
            with lock:
                if len(counts) == VEHICLES and min(counts.values()) >= 3:
                    break
            time.sleep(0.05)
        result = load.stop()
    finally:
        sub.loop_stop()
        sub.disconnect()
    with lock:
        assert sorted(counts) == [f"sim-{i:04d}" for i in range(VEHICLES)] and min(counts.values()) >= 3, counts
    return load, result


def _fly_fleet(broker, **kwargs) -> tuple[dict, dict]:
    """The fleet's result and the scheduling policies of its publishing thread and its clients'
    network threads, seen while they run."""
    policies: dict = {}
    real_run = FleetLoad._run

    def spy(self):
        policies["publisher"] = os.sched_getscheduler(0)
        policies["network"] = [os.sched_getscheduler(t.native_id) for t in threading.enumerate()
                               if t.name.startswith(f"paho-mqtt-client-fleet-load-{os.getpid()}-")]
        real_run(self)

    FleetLoad._run = spy
    try:
        _, result = _heard_every_vehicle(broker, kwargs)
    finally:
        FleetLoad._run = real_run
    return result, policies


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux's")
def test_an_idle_fleet_publishes_from_idle_threads(broker):
    result, policies = _fly_fleet(broker, idle=True)
    assert result["idle"] is True and result["errors"] == 0 and result["published"] >= 3 * VEHICLES
    assert policies["publisher"] == os.SCHED_IDLE
    assert len(policies["network"]) == 2 and set(policies["network"]) == {os.SCHED_IDLE}, policies
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the caller's thread is left as it was


def test_a_fleet_by_default_competes_as_an_equal(broker):
    result, policies = _fly_fleet(broker)
    assert result["idle"] is False and result["errors"] == 0
    assert policies["publisher"] == os.SCHED_OTHER and set(policies["network"]) == {os.SCHED_OTHER}, policies
