"""flightctl as a companion service against a real mosquitto broker and the SITL (real UDP), in
lockstep held to real time (``--speed 1``: wall time, the broker's time, is the vehicle's time
unless a loaded machine steps slower; what a command does is judged on the vehicle's clock).

Telemetry at 10 +- 1 Hz, a retained status with a will, live velocity commands that fly and
decay to hover, land; every kind of bad command refused with a reason (or dropped by the
broker's ACL), a command flood that leaves the loop on time; the broker killed and restarted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from flightctl.design import design
from flightctl.gains import load_gains
from flightctl.service.commands import sign_command

from ..conftest import REPO, SITL_GAINS, gcs_for, read_record

pytestmark = pytest.mark.sitl

def _reference_t90_s() -> float:
    """When the reference model's velocity reaches 90 % of a step (the law follows it)."""
    ref = design(load_gains(SITL_GAINS)).reference
    x = np.zeros(3)
    for k in range(1, 2000):
        x = ref.phi_m @ x + ref.gamma_m[:, 0]
        if x[2] >= 0.9:
            return k * 0.02
    raise AssertionError("the reference model never reaches 90 %")


def _start(sitl_factory, fly, tmp_path, broker, vehicle="veh1", *extra, instance=0):
    sitl = sitl_factory(speed=1, instance=instance)
    f = fly(sitl, tmp_path / f"run-{vehicle}", "--takeoff", "3", "--mqtt", broker.url(vehicle), "--vehicle-id", vehicle,
            *extra)
    return sitl, f


def _mission_reached(probe, vehicle, since=0.0, timeout_s=60.0):
    return probe.wait_for(f"flightctl/{vehicle}/telemetry", lambda d: d["state"] == "mission", timeout_s,
                          "the live mission", since)


def _command(probe, vehicle, doc, timeout_s=5.0):
    """Send one command; its ack."""
    t0 = time.monotonic()
    probe.publish(f"flightctl/{vehicle}/cmd", doc)
    want = doc.get("id") if isinstance(doc, dict) else None
    return probe.wait_for(f"flightctl/{vehicle}/ack", lambda a: a["id"] == want, timeout_s, f"the ack of {doc!r}", t0)


def test_telemetry_status_velocity_command_decay_and_land(sitl_factory, fly, tmp_path, broker, probe_factory):
    probe = probe_factory("ops")
    probe.wait_connected()
    sitl, f = _start(sitl_factory, fly, tmp_path, broker)
    status = probe.wait_for("flightctl/veh1/status", lambda d: d.get("online"), 30, "online status")
    assert status["controller"] == "rmismc" and status["gains"] == "sitl_hexa960" and status["version"]
    assert status["commands"] == "unauthenticated"  # no --command-key: the fleet can see it
    _mission_reached(probe, "veh1")
    # 10 +- 1 Hz of telemetry, each with what a fleet dashboard needs
    t0 = time.monotonic()
    time.sleep(3.0)  # (wall) the broker's clock is the wall clock: count 3 s of telemetry
    got = probe.on("flightctl/veh1/telemetry", t0)
    rate = (len(got) - 1) / (got[-1][0] - got[0][0])
    assert 9.0 <= rate <= 11.0, rate
    doc = got[-1][1]
    for key in ("t_s", "state", "mode", "armed", "vn_mps", "ve_mps", "target_vn_mps", "target_ve_mps", "z_m",
                "tilt_rad", "controller", "loop"):
        assert key in doc, key
    assert doc["mode"] == "OFFBOARD" and doc["armed"] and doc["loop"]["lateness_p99_ms"] is not None
    assert [d["seq"] for _, d in got] == list(range(got[0][1]["seq"], got[0][1]["seq"] + len(got)))
    # a velocity command flies within one reference-model rise time (plus the loop's lag and the
    # telemetry's 0.1 s sampling), judged on the vehicle's clock (t_s): a loaded machine may step slower
    t_cmd = time.monotonic()
    ack = _command(probe, "veh1", {"id": "v1", "command": "velocity", "vn_mps": 2.0, "ve_mps": 0.0, "hold_s": 6.0})
    assert ack == {**ack, "ok": True, "reason": "", "command": "velocity"}
    flying = probe.wait_for("flightctl/veh1/telemetry", lambda d: d["target_vn_mps"] == 2.0, 10.0, "the command's target",
                            t_cmd)
    reached = probe.wait_for("flightctl/veh1/telemetry", lambda d: d["vn_mps"] >= 1.8, 30.0,
                             "90 % of the commanded 2 m/s", t_cmd)
    assert reached["target_vn_mps"] == 2.0
    assert reached["t_s"] - flying["t_s"] <= _reference_t90_s() + 0.5, (flying, reached)
    # no renewal: after hold_s the target is zero and the vehicle comes back to hover
    decayed = probe.wait_for("flightctl/veh1/telemetry", lambda d: d["t_s"] > flying["t_s"] and d["target_vn_mps"] == 0.0,
                             30.0, "the decay to hover", t_cmd)
    assert 6.0 - 0.3 <= decayed["t_s"] - flying["t_s"] <= 6.0 + 0.3, (flying, decayed)
    probe.wait_for("flightctl/veh1/telemetry", lambda d: d["t_s"] > decayed["t_s"] and abs(d["vn_mps"]) < 0.3, 30.0,
                   "hover", t_cmd)
    # land ends the flight the way SIGTERM does: hold, then land
    assert _command(probe, "veh1", {"id": 9, "command": "land"})["ok"]
    assert f.wait(90) == 0, f.stderr[-2000:]
    assert f.summary["exit_reason"] == "land commanded: hold, then land"
    with gcs_for(sitl) as gcs:
        gcs.wait_until(lambda g: not g.armed, 60, "landed and disarmed")
    # the flight said goodbye: the retained status is offline (not just the will)
    probe.wait_for("flightctl/veh1/status", lambda d: d.get("online") is False, 10, "offline status")
    rows = read_record(tmp_path / "run-veh1" / "flight.csv")
    assert max(r["target_vn_mps"] for r in rows if isinstance(r["target_vn_mps"], float)) == 2.0


BAD = [
    (b"{not json", "JSON"),
    (b"[1, 2]", "object"),
    (b'{"id": 1, "command": "velocity", "vn_mps": NaN, "ve_mps": 0}', "NaN"),
    (b'{"id": 2, "command": "velocity", "vn_mps": "fast", "ve_mps": 0}', "vn_mps"),
    (b'{"id": 3, "command": "velocity", "vn_mps": 60.0, "ve_mps": 0}', "6.25"),
    (b'{"id": 4, "command": "teleport"}', "teleport"),
    (b'{"id": 5, "command": "hold", "please": true}', "please"),
    (b'{"command": "hold"}', "id"),
]


def test_bad_commands_are_refused_with_a_reason_and_never_fly(sitl_factory, fly, tmp_path, broker, probe_factory):
    probe = probe_factory("ops")
    probe.wait_connected()
    sitl, f = _start(sitl_factory, fly, tmp_path, broker)
    _mission_reached(probe, "veh1")
    for payload, needle in BAD:
        t0 = time.monotonic()
        probe.publish("flightctl/veh1/cmd", payload)
        ack = probe.wait_for("flightctl/veh1/ack", lambda a: True, 5.0, f"an ack for {payload!r}", t0)
        assert ack["ok"] is False and needle.lower() in ack["reason"].lower(), (payload, ack)
        assert "\n" not in ack["reason"]
    # not authorised by the broker: a wrong password cannot connect; the intruder and another
    # vehicle cannot publish commands here (mosquitto drops them: no ack, no effect)
    wrong = probe_factory("ops")
    wrong.client.username_pw_set("ops", "not-the-password")
    wrong.client.reconnect()
    time.sleep(1.0)  # (wall) give the broker time to refuse
    assert not wrong.connected.is_set() or wrong.refused
    t0 = time.monotonic()
    for user in ("intruder", "veh2"):
        p = probe_factory(user, subscribe=())
        p.wait_connected()
        p.publish("flightctl/veh1/cmd", {"id": f"from-{user}", "command": "velocity", "vn_mps": 3.0, "ve_mps": 0.0})
    time.sleep(1.5)  # (wall) time for an ack that must not come
    assert not [a for _, a in probe.on("flightctl/veh1/ack", t0) if str(a["id"]).startswith("from-")]
    tel = probe.on("flightctl/veh1/telemetry", t0)
    assert tel and all(d["target_vn_mps"] == 0.0 for _, d in tel)
    assert _command(probe, "veh1", {"id": "end", "command": "abort"})["ok"]
    assert f.wait(60) == 0
    assert f.summary["exit_reason"] == "abort commanded: handed back to the autopilot's hold"
    refused = f.summary["mqtt"]["checker"]
    assert refused["refused"] >= len(BAD), refused


def test_a_flood_of_commands_is_answered_and_leaves_the_loop_on_time(sitl_factory, fly, tmp_path, broker,
                                                                    probe_factory):
    probe = probe_factory("ops")
    probe.wait_connected()
    sitl, f = _start(sitl_factory, fly, tmp_path, broker)
    _mission_reached(probe, "veh1")
    time.sleep(2.0)  # (wall) a quiet stretch of flight to compare with
    t_flood = time.monotonic()
    for k in range(1000):  # one second of 1000 commands per second
        probe.publish("flightctl/veh1/cmd", {"id": k, "command": "hold"})
        if k % 10 == 9:
            time.sleep(0.01)
    t_end = time.monotonic()
    try:
        probe.wait_for("flightctl/veh1/ack", lambda a: a["id"] == 999, 20, "the last ack", t_flood)
    except AssertionError:
        pass  # the counts below say what went missing, and where
    acks = [a for _, a in probe.on("flightctl/veh1/ack", t_flood)]
    ok = [a for a in acks if a["ok"]]
    limited = [a for a in acks if not a["ok"]]
    assert _command(probe, "veh1", {"id": "end", "command": "abort"})["ok"]
    assert f.wait(60) == 0
    stats = f.summary["mqtt"]
    broker_log = [line for line in (tmp_path / "mosquitto.log").read_text().splitlines() if "drop" in line.lower()]
    assert len(acks) == 1000 and len({a["id"] for a in acks}) == 1000, (len(acks), stats, broker_log[:3])
    # the token bucket (20/s, bursts of 20) over the time the handler took to answer the flood
    # (1-1.5 s on a quiet machine; longer when the cores are shared): no more than it refills
    handled_s = max(a["t_unix_s"] for a in acks) - min(a["t_unix_s"] for a in acks)
    assert 20 <= len(ok) <= 20 + 20 * handled_s + 1, (len(ok), handled_s)
    assert all("rate limit" in a["reason"] for a in limited), limited[:2]
    rows = [r for r in read_record(tmp_path / "run-veh1" / "flight.csv") if r["state"] == "mission"]
    wall = np.array([r["wall_s"] for r in rows])  # flightctl's monotonic clock: the same clock as ours
    late = np.abs(np.array([r["tick_lateness_s"] for r in rows])) * 1e3
    quiet = late[(wall >= t_flood - 2.0) & (wall < t_flood)]
    during = late[(wall >= t_flood) & (wall <= t_end + 2.0)]
    assert quiet.size > 50 and during.size > 50
    print(f"tick lateness p99: quiet {np.percentile(quiet, 99):.2f} ms, during the flood {np.percentile(during, 99):.2f} ms")
    # in lockstep the lateness is trigger-to-tick; the runtime bench measures ~0.3 ms p99 idle and ~1 ms
    # beside a busy neighbour: the flood may cost the loop a busy neighbour's worth, and no more than 5 ms
    assert np.percentile(during, 99) < 5.0


def test_broker_killed_and_restarted_mid_flight(sitl_factory, fly, tmp_path, broker, probe_factory):
    probe = probe_factory("ops")
    probe.wait_connected()
    sitl, f = _start(sitl_factory, fly, tmp_path, broker)
    _mission_reached(probe, "veh1")
    assert _command(probe, "veh1", {"id": 1, "command": "velocity", "vn_mps": 1.0, "ve_mps": 0.0, "hold_s": 10})["ok"]
    broker.kill()
    time.sleep(2.0)  # (wall) the broker is gone for 2 s; the flight must not notice
    broker.start()
    t_back = time.monotonic()
    probe.wait_connected()
    doc = probe.wait_for("flightctl/veh1/telemetry", lambda d: True, 20, "telemetry after the restart", t_back)
    assert doc["state"] == "mission" and doc["mqtt"]["reconnects"] >= 1
    probe.wait_for("flightctl/veh1/status", lambda d: d.get("online"), 10, "online again", t_back)
    assert _command(probe, "veh1", {"id": "end", "command": "land"})["ok"]
    assert f.wait(90) == 0, f.stderr[-2000:]
    rows = read_record(tmp_path / "run-veh1" / "flight.csv")
    states = [r["state"] for r in rows]
    assert "failsafe-level" not in states  # the vehicle never noticed the broker


def test_authenticated_commands(sitl_factory, fly, tmp_path, broker, probe_factory):
    key = os.urandom(32)
    (tmp_path / "cmd.key").write_bytes(key)
    probe = probe_factory("ops")
    probe.wait_connected()
    sitl, f = _start(sitl_factory, fly, tmp_path, broker, "veh1", "--command-key", str(tmp_path / "cmd.key"))
    status = probe.wait_for("flightctl/veh1/status", lambda d: d.get("online"), 30, "online status")
    assert status["commands"] == "authenticated", status
    _mission_reached(probe, "veh1")
    t0 = time.monotonic()
    probe.publish("flightctl/veh1/cmd", {"id": 1, "command": "hold"})  # unsigned: its id is not trusted either
    unsigned = probe.wait_for("flightctl/veh1/ack", lambda a: True, 5, "the unsigned command's ack", t0)
    assert unsigned["id"] is None and not unsigned["ok"] and "not authenticated" in unsigned["reason"], unsigned
    other = sign_command({"id": 6, "command": "hold"}, key, time.time(), vehicle_id="veh2")  # right key, not for us
    t0 = time.monotonic()
    probe.publish("flightctl/veh1/cmd", other)
    not_ours = probe.wait_for("flightctl/veh1/ack", lambda a: a["id"] == 6, 5, "another vehicle's ack", t0)
    assert not not_ours["ok"] and '"veh2"' in not_ours["reason"] and '"veh1"' in not_ours["reason"], not_ours
    signed = sign_command({"id": 2, "command": "hold"}, key, time.time(), vehicle_id="veh1")
    t0 = time.monotonic()
    probe.publish("flightctl/veh1/cmd", signed)
    assert probe.wait_for("flightctl/veh1/ack", lambda a: a["id"] == 2, 5, "signed ack", t0)["ok"]
    t0 = time.monotonic()
    probe.publish("flightctl/veh1/cmd", signed)  # the same bytes again: a replay
    replay = probe.wait_for("flightctl/veh1/ack", lambda a: a["id"] == 2, 5, "replay ack", t0)
    assert not replay["ok"] and "replay" in replay["reason"].lower()
    stale = sign_command({"id": 3, "command": "hold"}, key, time.time() - 60, vehicle_id="veh1")
    t0 = time.monotonic()
    probe.publish("flightctl/veh1/cmd", stale)
    assert not probe.wait_for("flightctl/veh1/ack", lambda a: a["id"] == 3, 5, "stale ack", t0)["ok"]
    wrong = sign_command({"id": 4, "command": "hold"}, os.urandom(32), time.time(), vehicle_id="veh1")
    t0 = time.monotonic()
    probe.publish("flightctl/veh1/cmd", wrong)
    probe.wait_for("flightctl/veh1/ack", lambda a: a["ok"] is False, 5, "wrong-key ack", t0)
    done = sign_command({"id": 5, "command": "abort"}, key, time.time(), vehicle_id="veh1")
    t0 = time.monotonic()
    probe.publish("flightctl/veh1/cmd", done)
    assert probe.wait_for("flightctl/veh1/ack", lambda a: a["id"] == 5, 5, "abort ack", t0)["ok"]
    assert f.wait(60) == 0


def test_two_vehicles_on_one_broker_and_watch_lists_both(sitl_factory, fly, tmp_path, broker, probe_factory):
    probe = probe_factory("ops")
    probe.wait_connected()
    flights = [_start(sitl_factory, fly, tmp_path, broker, vid, instance=n) for n, vid in enumerate(("veh1", "veh2"))]
    for vid in ("veh1", "veh2"):
        _mission_reached(probe, vid)
    r = subprocess.run([sys.executable, "-m", "flightctl", "watch", "--mqtt", broker.url("watcher"), "--json", "--for", "2"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    rows = {v["vehicle_id"]: v for v in doc["vehicles"]}
    assert set(rows) == {"veh1", "veh2"}, rows
    assert all(v["online"] and v["state"] == "mission" and v["mode"] == "OFFBOARD" for v in rows.values()), rows
    # each vehicle takes only its own commands
    # hold_s runs on the vehicle's clock, which the SITL may run faster than the 10 Hz (wall) telemetry
    # samples it (fresh-clone CI: 5 s of hold passed between two samples): any part of the hold or
    # its decay shows the command taken
    assert _command(probe, "veh2", {"id": "v", "command": "velocity", "vn_mps": 1.5, "ve_mps": 0.0, "hold_s": 10})["ok"]
    t0 = time.monotonic()
    probe.wait_for("flightctl/veh2/telemetry", lambda d: d["target_vn_mps"] > 0.0, 5, "veh2's target", t0)
    assert all(d["target_vn_mps"] == 0.0 for _, d in probe.on("flightctl/veh1/telemetry", t0))
    for vid, (_, f) in zip(("veh1", "veh2"), flights):
        assert _command(probe, vid, {"id": "end", "command": "abort"})["ok"]
        assert f.wait(60) == 0


def test_mqtt_over_tls_with_our_ca(sitl_factory, fly, tmp_path, tls_broker, probe_factory):
    """mqtts:// with --mqtt-tls CA: the flight's status and telemetry arrive through the TLS listener."""
    probe = probe_factory("ops")  # on the plain listener: the same broker
    probe.wait_connected()
    sitl = sitl_factory(speed=1)
    f = fly(sitl, tmp_path / "run", "--takeoff", "3", "--mqtt", tls_broker.url("veh1", tls=True), "--vehicle-id", "veh1",
            "--mqtt-tls", str(tls_broker.ca))
    probe.wait_for("flightctl/veh1/status", lambda d: d.get("online"), 30, "online status over TLS")
    _mission_reached(probe, "veh1")
    assert _command(probe, "veh1", {"id": "end", "command": "abort"})["ok"]
    assert f.wait(60) == 0, f.stderr[-2000:]
    assert f.summary["mqtt"]["reconnects"] == 0


def test_a_broker_we_do_not_trust_is_not_used(tmp_path, tls_broker):
    """A CA that did not sign the broker's certificate: no connection, a reason, retries."""
    import asyncio

    from flightctl.service.mqtt import MqttService, parse_mqtt_url

    from .conftest import make_certificates

    other_ca, _, _ = make_certificates(tmp_path, "other")
    service = MqttService(parse_mqtt_url(tls_broker.url("veh1", tls=True)), "veh1", {"vehicle_id": "veh1"},
                          lambda: {}, lambda payload: {}, tls_ca=str(other_ca))

    async def attempt():
        task = asyncio.create_task(service.run())
        await asyncio.sleep(2.0)
        await service.close()
        await asyncio.wait_for(task, 10)

    asyncio.run(attempt())
    assert not service.stats["connected"] and service.stats["reconnects"] >= 1
    assert "certificate" in service.stats["last_error"].lower(), service.stats["last_error"]
