"""The MQTT side's last words (a real mosquitto): a command that ends the flight at once (abort hands back
within a few ticks) still has its ack published, before the retained "offline". In fresh-clone CI the
ack of an abort was lost to the close that followed it (tests/service/test_mqtt_flight.py's two-vehicle
test: the vehicle had taken the command, its record says so, and no ack reached the broker); before the
fix this test saw the ack arrive after the goodbye. Two causes: the close cancelled the publisher with
the ack still queued, and on Python 3.11 ``asyncio.wait_for`` loses a cancel that meets its wake-up, so
the publisher outlived the close."""

from __future__ import annotations

import asyncio
import json
import time

from flightctl.service.mqtt import MqttService, parse_mqtt_url


async def test_an_ack_made_as_the_flight_closes_goes_out_before_the_goodbye(broker, probe_factory):
    probe = probe_factory("ops")
    await asyncio.to_thread(probe.wait_connected)
    service: MqttService | None = None

    def handle(payload: bytes) -> dict:
        # what abort does: the flight is over at once, and the runtime closes the MQTT side
        service._closing.set()  # (close() without its await: the same event, at once)
        return {"id": json.loads(payload)["id"], "ok": True, "reason": "", "command": "abort"}

    for n in range(5):  # the close races the publisher: five rounds
        vid = "veh1"
        service = MqttService(parse_mqtt_url(broker.url(vid)), vid, {"vehicle_id": vid}, lambda: {"vehicle_id": vid},
                              handle, telemetry_hz=10.0)
        t0 = time.monotonic()
        run = asyncio.create_task(service.run())
        await asyncio.to_thread(probe.wait_for, f"flightctl/{vid}/status", lambda d: d.get("online") is True, 10,
                                "online status", t0)
        probe.publish(f"flightctl/{vid}/cmd", {"id": f"end-{n}", "command": "abort"})
        await asyncio.wait_for(run, 10)
        ack = await asyncio.to_thread(probe.wait_for, f"flightctl/{vid}/ack", lambda a: a["id"] == f"end-{n}", 5,
                                      "the abort's ack", t0)
        assert ack["ok"] and service.stats["acks_sent"] == 1, service.stats
        await asyncio.to_thread(probe.wait_for, f"flightctl/{vid}/status", lambda d: d.get("online") is False, 5,
                                "the offline status", t0)
        acked = [t for t, a in probe.on(f"flightctl/{vid}/ack", t0) if a["id"] == f"end-{n}"]
        offline = [t for t, d in probe.on(f"flightctl/{vid}/status", t0) if d.get("online") is False]
        assert acked[0] <= offline[0], (acked, offline)  # the ack, then the goodbye
