"""``flightctl serve --config`` as systemd runs it, against the SITL over real UDP and a real
mosquitto: a NOTIFY_SOCKET this test listens on (READY, STATUS, WATCHDOG, STOPPING), a pilot on the
ground station who engages it twice, the MQTT password only in a file, SIGTERM; a Foxglove client
connected to serve's WebSocket server across both flights, and each flight's flight.mcap."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flightctl.exits import ExitCode
from flightctl.viewer.topics import VELOCITY_TOPIC

from ..conftest import REPO, gcs_for
from ..viewer import foxglove_client

pytestmark = pytest.mark.sitl


class NotifySocket:
    """What a service sends to systemd: every datagram on a unix socket, with its arrival time."""

    def __init__(self, path: Path):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            for line in data.decode().splitlines():
                self.messages.append((time.monotonic(), line))

    def lines(self, key: str, since: int = 0) -> list[tuple[float, str]]:
        return [(t, line) for t, line in self.messages[since:] if line.startswith(key + "=")]

    def wait_for(self, key: str, pred, timeout_s: float, what: str, since: int = 0) -> None:
        """Until a ``key`` line (from message number ``since`` on) satisfies ``pred``."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if any(pred(line.split("=", 1)[1]) for _, line in self.lines(key, since)):
                return
            time.sleep(0.05)
        raise AssertionError(f"no {key} {what} in {timeout_s:g} s; got {[m for _, m in self.messages][-10:]}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def _free_port() -> int:
    from sitl.runner import free_tcp_port

    return free_tcp_port()


class _Viewer(threading.Thread):
    """A Foxglove client on serve's server from start to SIGTERM (one connection, every session)."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port, self.got, self.error = port, None, None

    def run(self) -> None:
        import asyncio

        try:
            self.got = asyncio.run(foxglove_client.watch(f"ws://127.0.0.1:{self.port}", [VELOCITY_TOPIC], 300))
        except BaseException as exc:  # noqa: BLE001 - the test reports it
            self.error = exc


def _write_config(tmp_path: Path, sitl, broker, foxglove_port: int | None = None) -> Path:
    (tmp_path / "mqtt-password").write_text("veh1-pw\n")
    cfg = tmp_path / "flightctl.toml"
    cfg.write_text(f"""
[vehicle]
connect = "udpin:127.0.0.1:{sitl.client_port}"
gains = "sitl_hexa960"
engage = "pilot"
clock = "lockstep"
[mqtt]
url = "mqtt://veh1@127.0.0.1:{broker.port}"
password_file = "{tmp_path / 'mqtt-password'}"
vehicle_id = "veh1"
[runs]
dir = "{tmp_path / 'runs'}"
keep = 10
""" + (f'[foxglove]\nlisten = "127.0.0.1:{foxglove_port}"\n' if foxglove_port else ""))
    return cfg


def _engage_and_take_back(gcs, runs: Path, n: int, probe) -> None:
    """The pilot selects OFFBOARD, commands a velocity over MQTT, selects Hold; flight ``n`` ends."""
    since = time.monotonic()
    assert gcs.set_mode("OFFBOARD")
    probe.wait_for("flightctl/veh1/telemetry", lambda d: d["state"] == "mission", 30, "the mission", since_s=since)
    probe.publish("flightctl/veh1/cmd", {"id": n, "command": "velocity", "vn_mps": 2.0, "ve_mps": 0.0, "hold_s": 5.0})
    probe.wait_for("flightctl/veh1/ack", lambda d: d["id"] == n, 10, f"the ack of command {n}")
    ack = [d for _, d in probe.on("flightctl/veh1/ack") if d["id"] == n][-1]
    assert ack["ok"], ack
    gcs.wait_until(lambda g: g.tm.position is not None and g.tm.position.vn_mps > 1.5, 30,
                   f"flight {n} following the MQTT velocity")
    assert gcs.set_mode("AUTO.LOITER")
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end:
        done = [p for p in runs.iterdir() if (p / "run.json").exists()
                and json.loads((p / "run.json").read_text()).get("exit_status") == "TAKEN_OVER"]
        if len(done) == n:
            return
        time.sleep(0.1)
    raise AssertionError(f"flight {n} did not end taken over: {sorted(p.name for p in runs.iterdir())}")


def test_serve_waits_for_the_pilot_twice_and_stops_on_sigterm(sitl_factory, broker, probe_factory, tmp_path):
    sitl = sitl_factory()
    port = _free_port()
    cfg = _write_config(tmp_path, sitl, broker, foxglove_port=port)
    notify = NotifySocket(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), WATCHDOG_USEC="2000000", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "flightctl", "serve", "--config", str(cfg)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    viewer = _Viewer(port)
    viewer.start()
    probe = probe_factory("ops")
    try:
        cmdline = Path(f"/proc/{proc.pid}/cmdline").read_bytes().decode()
        assert "veh1-pw" not in cmdline  # the password is only in its file
        notify.wait_for("READY", lambda v: v == "1", 60, "once the vehicle answered")
        with gcs_for(sitl) as gcs:
            probe.wait_for("flightctl/veh1/status", lambda d: d.get("online") and d["commands"] == "unauthenticated",
                           30, "the service online")
            gcs.arm()
            gcs.take_off(5.0)
            gcs.wait_until(lambda g: g.mode == "AUTO.LOITER" and -g.tm.position.z_m > 4.5, 60, "the pilot's hover")
            notify.wait_for("STATUS", lambda v: v.startswith("waiting"), 30, "waiting for the pilot")
            runs = tmp_path / "runs"
            _engage_and_take_back(gcs, runs, 1, probe)
            pings_before = len(notify.lines("WATCHDOG"))
            notify.wait_for("STATUS", lambda v: v.startswith("waiting") and v.endswith("; 1 flight"), 30, "waiting again")
            _engage_and_take_back(gcs, runs, 2, probe)
            assert len(notify.lines("WATCHDOG")) > pings_before  # the loop kept pinging through flight 2
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        notify.close()
    assert proc.returncode == ExitCode.OK, err[-3000:]
    assert notify.lines("STOPPING") and len(notify.lines("READY")) == 1
    pings = [t for t, _ in notify.lines("WATCHDOG")]
    assert len(pings) >= 5 and max(b - a for a, b in zip(pings, pings[1:])) < 2.0  # WatchdogSec 2 s: never late
    folders = sorted(p for p in (tmp_path / "runs").iterdir())
    assert len(folders) == 2, [p.name for p in folders]  # the sessions that flew nothing left none
    for folder in folders:
        summary = json.loads((folder / "run.json").read_text())
        assert summary["exit_status"] == "TAKEN_OVER" and summary["engaged"] and summary["engage"] == "pilot"
        assert (folder / "flight.csv").stat().st_size > 10_000 and (folder / "flight.tlog").exists()
        # each flight its own flight.mcap, every row of its record in it
        from flightctl.viewer.mcap_record import read_mcap

        mcap = read_mcap(folder / "flight.mcap")
        rows = (folder / "flight.csv").read_text().count("\n") - 1
        assert mcap.finished and len(mcap.rows) == rows and summary["viewer"]["mcap"]["rows"] == rows
    # the Foxglove server stayed up across the sessions: one connection saw both flights fly
    viewer.join(30)
    assert viewer.error is None and viewer.got is not None, repr(viewer.error)
    docs = [doc for _, doc in viewer.got.messages[VELOCITY_TOPIC]]
    sessions = 1 + sum(b["tick"] < a["tick"] for a, b in zip(docs, docs[1:]))  # each session's ticks from 0
    assert sessions >= 2 and max(abs(d["target_fwd_mps"] or 0.0) for d in docs) == pytest.approx(2.0, abs=0.05)
    # journald-ready: plain lines, no colour or boxes when stderr is not a terminal
    assert "\x1b[" not in err and "veh1-pw" not in err
    assert "INFO flightctl.serve: " in err and "OFFBOARD selected by the pilot: flying" in err


def test_a_serial_link_unplugged_mid_hover_is_reopened_and_the_record_says_when(sitl_factory, tmp_path):
    """TELEM2 over USB: the cable pulled while flightctl hovers the vehicle. The vehicle's own
    offboard-loss failsafe holds it; flightctl's flight ends (stale telemetry) with the loss in its
    record; plugged back in, the service reopens the device and waits for the pilot again."""
    from ..runtime.stream_relay import StreamRelay

    sitl = sitl_factory(lockstep_timeout_s=0.5)
    notify = NotifySocket(tmp_path / "notify.sock")
    with StreamRelay(sitl.client_port, "pty", link_path=tmp_path / "ttyFC") as relay, gcs_for(sitl) as gcs:
        cfg = tmp_path / "flightctl.toml"
        cfg.write_text(f"""
[vehicle]
connect = "serial://{relay.device}:921600"
gains = "sitl_hexa960"
mission = "hover"
clock = "lockstep"
[runs]
dir = "{tmp_path / 'runs'}"
""")
        env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), PYTHONUNBUFFERED="1")
        proc = subprocess.Popen([sys.executable, "-m", "flightctl", "serve", "--config", str(cfg)], cwd=REPO,
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            notify.wait_for("READY", lambda v: v == "1", 60, "once the vehicle answered")
            gcs.arm()
            gcs.take_off(5.0)
            gcs.wait_until(lambda g: g.mode == "AUTO.LOITER" and -g.tm.position.z_m > 4.5, 60, "the pilot's hover")
            notify.wait_for("STATUS", lambda v: v.startswith("waiting"), 30, "waiting for the pilot")
            assert gcs.set_mode("OFFBOARD")
            notify.wait_for("STATUS", lambda v: v.startswith("mission"), 30, "the hover mission")
            t_flying = gcs.tm.vehicle_time_s
            gcs.wait_until(lambda g: g.tm.vehicle_time_s > t_flying + 2.0, 30, "2 s of flightctl's hover")
            relay.unplug()
            # the vehicle's own failsafe (COM_OF_LOSS_T) covers the gap: Hold, airborne
            gcs.wait_until(lambda g: g.mode == "AUTO.LOITER", 30, "the vehicle's offboard-loss failsafe")
            assert gcs.armed and -gcs.tm.position.z_m > 3.0
            lost_at = len(notify.messages)
            notify.wait_for("STATUS", lambda v: v.startswith("connecting") or v.startswith("between"), 30,
                            "the service reconnecting", since=lost_at)
            replugged_at = len(notify.messages)
            relay.replug()
            notify.wait_for("STATUS", lambda v: v.startswith("waiting"), 60, "waiting for the pilot again",
                            since=replugged_at)
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
            notify.close()
    assert proc.returncode == ExitCode.OK, err[-3000:]
    (folder,) = sorted((tmp_path / "runs").iterdir())  # the one flight; the sessions after it flew nothing
    summary = json.loads((folder / "run.json").read_text())
    assert summary["exit_status"] == "STALE_TELEMETRY", summary["exit_reason"]
    assert summary["link"]["lost"] == 1
    lost = [t for t, what in summary["link_events"] if "lost" in what]
    assert lost and "ttyFC" in [what for _, what in summary["link_events"] if "lost" in what][0]
    rows = [line.split(",") for line in (folder / "flight.csv").read_text().splitlines()]
    header, rows = rows[0], rows[1:]
    wall = header.index("wall_s")
    states = [r[header.index("state")] for r in rows]
    # the record says when: its mission rows end at the loss, then the failsafe's rows
    last_mission = max(float(r[wall]) for r, s in zip(rows, states) if s == "mission")
    assert abs(last_mission - lost[0]) < 2.0 and "failsafe-level" in states and states[-1] == "done"
    assert "serial" in err and "lost" in err
