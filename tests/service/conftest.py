"""A real mosquitto broker per test (Debian's package; `.ci/run` installs it) on a free port, with a
password file and an ACL, and a paho-mqtt probe that records what arrives and sends commands.

Users (password = name + "-pw"): ``veh1``, ``veh2`` (each vehicle may write only its own status,
telemetry and ack and read only its own cmd: the ACL's ``pattern`` lines with ``%u``), ``ops``
(reads and commands everything), ``watcher`` (reads everything), ``intruder`` (reads telemetry,
may publish nothing: its commands are dropped by the broker).
"""

from __future__ import annotations

import getpass
import json
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.sitl

USERS = ("veh1", "veh2", "ops", "watcher", "intruder")
ACL = """\
pattern write flightctl/%u/status
pattern write flightctl/%u/telemetry
pattern write flightctl/%u/ack
pattern read flightctl/%u/cmd

user ops
topic readwrite flightctl/#

user watcher
topic read flightctl/#

user intruder
topic read flightctl/+/telemetry
"""


def pytest_collection_modifyitems(config, items):
    here = Path(__file__).parent
    if shutil.which("mosquitto") is None:
        for item in items:
            if Path(str(item.fspath)).is_relative_to(here):
                item.add_marker(pytest.mark.skip(reason="no mosquitto broker installed (apt-get install mosquitto; "
                                                        ".ci/run does)"))


def _free_tcp_port() -> int:
    from sitl.runner import free_tcp_port

    return free_tcp_port()


def make_certificates(folder: Path, name: str = "ca") -> tuple[Path, Path, Path]:
    """A throwaway CA and a server certificate for 127.0.0.1 (openssl): (ca.pem, server.pem, server.key)."""
    ca_key, ca, key, csr, cert = (folder / f"{name}.key", folder / f"{name}.pem", folder / f"{name}-server.key",
                                  folder / f"{name}-server.csr", folder / f"{name}-server.pem")
    san = folder / f"{name}-san.cnf"
    san.write_text("subjectAltName=IP:127.0.0.1\n")
    for cmd in (["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", ca_key, "-out", ca, "-days", "2",
                 "-subj", f"/CN=flightctl test {name}"],
                ["req", "-newkey", "rsa:2048", "-nodes", "-keyout", key, "-out", csr, "-subj", "/CN=127.0.0.1"],
                ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-out", cert, "-days", "2",
                 "-extfile", san]):
        subprocess.run(["openssl", *map(str, cmd)], check=True, capture_output=True)
    return ca, cert, key


class Broker:
    """mosquitto on 127.0.0.1:port (and, with ``tls``, an MQTT-over-TLS listener on ``tls_port``
    with a throwaway CA, ``ca``); ``kill()`` and ``start()`` again on the same ports."""

    def __init__(self, folder: Path, tls: bool = False):
        self.folder = folder
        self.port = _free_tcp_port()
        self.tls_port = self.ca = None
        passwords = folder / "passwd"
        passwords.write_text("")
        for user in USERS:
            subprocess.run(["mosquitto_passwd", "-b", str(passwords), user, f"{user}-pw"], check=True,
                           capture_output=True)
        (folder / "acl").write_text(ACL)
        (folder / "mosquitto.conf").write_text(
            # run as us: as root, mosquitto would switch to its own user, which cannot read our temp dir
            f"user {getpass.getuser()}\n"
            f"listener {self.port} 127.0.0.1\nallow_anonymous false\npassword_file {passwords}\n"
            f"acl_file {folder / 'acl'}\npersistence false\nlog_dest file {folder / 'mosquitto.log'}\n"
            "log_type error\nlog_type warning\nlog_type notice\n")
        if tls:
            self.tls_port = _free_tcp_port()
            self.ca, cert, key = make_certificates(folder)
            with open(folder / "mosquitto.conf", "a") as conf:
                conf.write(f"listener {self.tls_port} 127.0.0.1\ncafile {self.ca}\ncertfile {cert}\nkeyfile {key}\n")
        self.proc: subprocess.Popen | None = None

    def url(self, user: str, tls: bool = False) -> str:
        if tls:
            return f"mqtts://{user}:{user}-pw@127.0.0.1:{self.tls_port}"
        return f"mqtt://{user}:{user}-pw@127.0.0.1:{self.port}"

    def start(self) -> None:
        self.proc = subprocess.Popen(["mosquitto", "-c", str(self.folder / "mosquitto.conf")],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                return
            except OSError:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"mosquitto exited: {self.proc.stderr.read().decode()[-500:]}")
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not listen within 10 s")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(5)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def broker(tmp_path):
    b = Broker(tmp_path)
    b.start()
    yield b
    b.stop()


@pytest.fixture
def tls_broker(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make a test CA")
    b = Broker(tmp_path, tls=True)
    b.start()
    yield b
    b.stop()


class Probe:
    """A paho-mqtt client (its own thread) that records every message on ``subscribe`` topics."""

    def __init__(self, broker: Broker, user: str, subscribe=("flightctl/#",)):
        import paho.mqtt.client as paho

        self.messages: list[tuple[float, str, bytes]] = []  # (monotonic arrival, topic, payload)
        self._lock = threading.Lock()
        self.connected = threading.Event()
        self.refused = None
        self.client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"probe-{user}-{os.getpid()}-{id(self)}")
        self.client.username_pw_set(user, f"{user}-pw")
        self._topics = subscribe

        def on_connect(client, userdata, flags, reason, properties):
            if reason.is_failure:
                self.refused = str(reason)
                return
            for t in self._topics:
                client.subscribe(t)
            self.connected.set()

        def on_message(client, userdata, msg):
            with self._lock:
                self.messages.append((time.monotonic(), msg.topic, msg.payload))

        self.client.on_connect, self.client.on_message = on_connect, on_message
        self.client.reconnect_delay_set(0.2, 1.0)
        self.client.connect_async("127.0.0.1", broker.port, keepalive=10)
        self.client.loop_start()

    def wait_connected(self, timeout_s: float = 10.0) -> None:
        if not self.connected.wait(timeout_s):
            raise AssertionError(f"probe did not connect: {self.refused}")

    def publish(self, topic: str, payload) -> None:
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        self.client.publish(topic, data, qos=0)

    def on(self, topic: str, since_s: float = 0.0) -> list[tuple[float, dict]]:
        with self._lock:
            msgs = [(t, p) for t, top, p in self.messages if top == topic and t >= since_s]
        return [(t, json.loads(p)) for t, p in msgs]

    def wait_for(self, topic: str, pred, timeout_s: float, what: str, since_s: float = 0.0):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for t, doc in self.on(topic, since_s):
                if pred(doc):
                    return doc
            time.sleep(0.02)
        last = self.on(topic, since_s)[-3:]
        raise AssertionError(f"no {what} on {topic} within {timeout_s:g} s (last: {last})")

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


@pytest.fixture
def probe_factory(request):
    broker = request.getfixturevalue("tls_broker" if "tls_broker" in request.fixturenames else "broker")
    probes: list[Probe] = []

    def make(user: str = "ops", subscribe=("flightctl/#",)) -> Probe:
        p = Probe(broker, user, subscribe)
        probes.append(p)
        return p

    yield make
    for p in probes:
        p.close()
