"""A fleet past one broker: a site mosquitto bridged to a central one with docs/mosquitto-bridge.conf
as shipped (only its address, CA and credentials replaced), 20 simulated companions on the site
broker (sitl/fleet_load.py), ``flightctl watch --json`` on the central one: every vehicle listed,
sorted, filtered by state and paged; commands go down, acks come up, the retained status too."""

from __future__ import annotations

import getpass
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sitl.fleet_load import FleetLoad

from ..conftest import REPO
from .conftest import _free_tcp_port, make_certificates

BRIDGE = REPO / "docs" / "mosquitto-bridge.conf"
VEHICLES = 20


def _mosquitto(folder: Path, conf: str) -> subprocess.Popen:
    path = folder / "mosquitto.conf"
    path.write_text(f"user {getpass.getuser()}\npersistence false\nlog_dest file {folder / 'mosquitto.log'}\n" + conf)
    return subprocess.Popen(["mosquitto", "-c", str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_listening(port: int, proc: subprocess.Popen) -> None:
    import socket

    t_end = time.monotonic() + 10
    while time.monotonic() < t_end:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            assert proc.poll() is None, proc.stderr.read().decode()[-500:]
            time.sleep(0.05)
    raise AssertionError(f"mosquitto did not listen on {port}")


def _watch(url: str, *args: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "flightctl", "watch", "--mqtt", url, "--json", "--for", "1", *args],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture
def bridged(tmp_path):
    """(site URL, central URL for the operators): the central broker with TLS and passwords."""
    central, site = tmp_path / "central", tmp_path / "site"
    central.mkdir()
    site.mkdir()
    ca, cert, key = make_certificates(central)
    c_port, c_tls, s_port = _free_tcp_port(), _free_tcp_port(), _free_tcp_port()
    passwd = central / "passwd"
    passwd.write_text("")
    for user in ("site1-bridge", "ops"):
        subprocess.run(["mosquitto_passwd", "-b", str(passwd), user, f"{user}-pw"], check=True, capture_output=True)
    (central / "acl").write_text("user site1-bridge\ntopic readwrite flightctl/#\ntopic readwrite bridges/site1/#\n\n"
                                 "user ops\ntopic readwrite flightctl/#\ntopic read bridges/#\n")
    procs = [_mosquitto(central, f"listener {c_port} 127.0.0.1\nlistener {c_tls} 127.0.0.1\ncafile {ca}\n"
                                 f"certfile {cert}\nkeyfile {key}\nallow_anonymous false\npassword_file {passwd}\n"
                                 f"acl_file {central / 'acl'}\n")]
    # (the listener options of mosquitto.conf apply to the listener before them: the TLS ones to c_tls)
    bridge = BRIDGE.read_text()
    for key_, value in (("address", f"127.0.0.1:{c_tls}"), ("bridge_cafile", str(ca)),
                        ("remote_password", "site1-bridge-pw")):
        bridge, n = re.subn(rf"^{key_} .*$", f"{key_} {value}", bridge, flags=re.M)
        assert n == 1, key_
    procs.append(_mosquitto(site, f"listener {s_port} 127.0.0.1\nallow_anonymous true\n" + bridge))
    try:
        _wait_listening(c_port, procs[0])
        _wait_listening(s_port, procs[1])
        yield f"mqtt://127.0.0.1:{s_port}", f"mqtt://ops:ops-pw@127.0.0.1:{c_port}"
    finally:
        for p in procs:
            p.terminate()
            p.wait(5)


def test_two_bridged_brokers_carry_the_fleet_both_ways(bridged):
    import paho.mqtt.client as paho

    site, central = bridged
    load = FleetLoad(site, VEHICLES, hz=10.0, clients=1).start()
    got: dict[str, list] = {"site": [], "central": []}

    def probe(where: str, url: str, topic: str):
        from urllib.parse import urlsplit

        u = urlsplit(url)
        c = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"probe-{where}")
        if u.username:
            c.username_pw_set(u.username, u.password)
        c.on_connect = lambda cl, *a: cl.subscribe(topic)
        c.on_message = lambda cl, ud, m: got[where].append((m.topic, m.payload))
        c.connect(u.hostname, u.port)
        c.loop_start()
        return c

    probes = [probe("site", site, "flightctl/+/cmd"), probe("central", central, "flightctl/+/ack")]
    try:
        t_end = time.monotonic() + 30  # the bridge connects with back-off: wait for it, at most this long
        doc = {"vehicles": []}
        while time.monotonic() < t_end and not (len(doc["vehicles"]) == VEHICLES and doc["stale"] == 0):
            doc = _watch(central)
        assert doc["total"] == VEHICLES and doc["stale"] == 0, doc
        assert [v["vehicle_id"] for v in doc["vehicles"]] == [f"sim-{i:04d}" for i in range(VEHICLES)]
        assert all(v["online"] and v["version"] == "sim" and v["received_age_s"] < 3 for v in doc["vehicles"])
        assert doc["by_state"] == {"hover": 4, "mission": 12, "waiting": 4}
        # filtered by state, sorted, paged
        page = _watch(central, "--state", "mission", "--page", "2", "--page-size", "5")
        assert page["matching"] == 12 and page["pages"] == 3 and page["page"] == 2
        # (sim-N flies "mission" for N % 5 in 0, 1, 2: 0 1 2 5 6 | 7 10 11 12 15 | 16 17)
        assert [v["vehicle_id"] for v in page["vehicles"]] == ["sim-0007", "sim-0010", "sim-0011", "sim-0012",
                                                               "sim-0015"]
        # down: a command published centrally reaches the site; up: an ack published on the site arrives
        pub_c, pub_s = probes[1], probes[0]
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not (got["site"] and got["central"]):
            pub_c.publish("flightctl/sim-0003/cmd", json.dumps({"id": 1, "command": "hold"}))
            pub_s.publish("flightctl/sim-0003/ack", json.dumps({"id": 1, "ok": True}))
            time.sleep(0.1)
        assert got["site"][0] == ("flightctl/sim-0003/cmd", json.dumps({"id": 1, "command": "hold"}).encode())
        assert got["central"][0][0] == "flightctl/sim-0003/ack"
    finally:
        result = load.stop()
    assert result["published"] > 0 and result["errors"] == 0
    # the retained offline status of each crosses the bridge: all offline, marked stale
    t_end = time.monotonic() + 10
    while time.monotonic() < t_end:
        gone = _watch(central, "--state", "offline")
        if gone["matching"] == VEHICLES:
            break
    assert gone["matching"] == VEHICLES and gone["stale"] == VEHICLES, gone["by_state"]
    for p in probes:
        p.loop_stop()
        p.disconnect()
