"""``flightctl serve``'s configuration, the systemd unit that runs it, and its health pings: the
file and the environment in, a config or one line out; ``systemd-analyze verify`` (Debian's
systemd) on the shipped unit; the watchdog only while the control loop ticks."""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from flightctl.service.config import ConfigError, load_config, parse_config
from flightctl.service.sdnotify import SystemdNotifier

REPO = Path(__file__).resolve().parents[2]
MINIMAL = {"vehicle": {"connect": "udpin://0.0.0.0:14540", "gains": "hexa960"},
           "mqtt": {"url": "mqtt://hexa1@broker.local:1883", "vehicle_id": "hexa1"}}


def _doc(**sections):
    doc = {k: dict(v) for k, v in MINIMAL.items()}
    for name, table in sections.items():
        doc.setdefault(name, {}).update(table)
    return doc


def test_the_shipped_example_and_the_defaults():
    import tomllib

    example = REPO / "systemd" / "flightctl.toml"  # (its secret files live on the vehicle: parsed, not loaded)
    cfg = parse_config(tomllib.loads(example.read_text()), {}, str(example))
    assert cfg.vehicle.engage == "pilot" and cfg.vehicle.flow_control == "rtscts"
    assert cfg.runs.dir == "/var/lib/flightctl/runs" and cfg.runs.keep == 100 and cfg.mqtt.vehicle_id == "hexa1"
    minimal = parse_config(MINIMAL, {})
    assert minimal.vehicle.engage == "pilot" and minimal.runs.dir == "runs" and minimal.log.level == "info"
    # under systemd (StateDirectory=flightctl): run folders in /var/lib/flightctl/runs, not in /
    assert parse_config(MINIMAL, {"STATE_DIRECTORY": "/var/lib/flightctl"}).runs.dir == "/var/lib/flightctl/runs"


def test_every_key_also_from_the_environment():
    env = {"FLIGHTCTL_VEHICLE_CONNECT": "serial:///dev/ttyUSB0:57600", "FLIGHTCTL_RUNS_KEEP": "7",
           "FLIGHTCTL_VEHICLE_FETCH_ULOG": "true", "FLIGHTCTL_MQTT_TELEMETRY_HZ": "5",
           "FLIGHTCTL_PX4_SITL": "/elsewhere"}  # another of flightctl's variables: not the config's
    cfg = parse_config(MINIMAL, env)
    assert cfg.vehicle.connect == "serial:///dev/ttyUSB0:57600" and cfg.runs.keep == 7
    assert cfg.vehicle.fetch_ulog is True and cfg.mqtt.telemetry_hz == 5.0
    # a whole section from the environment
    only_env = parse_config({"vehicle": MINIMAL["vehicle"]}, {"FLIGHTCTL_MQTT_URL": "mqtt://a@b:1883",
                                                              "FLIGHTCTL_MQTT_VEHICLE_ID": "a"})
    assert only_env.mqtt.url == "mqtt://a@b:1883"
    # the operator's view: flight.mcap by default, the Foxglove server only when asked (file or environment)
    assert cfg.runs.mcap is True and cfg.foxglove is None
    view = parse_config(_doc(foxglove={"listen": "0.0.0.0:8765"}), {"FLIGHTCTL_RUNS_MCAP": "false"})
    assert view.foxglove.listen == "0.0.0.0:8765" and view.runs.mcap is False
    assert parse_config(MINIMAL, {"FLIGHTCTL_FOXGLOVE_LISTEN": "8766"}).foxglove.listen == "8766"


@pytest.mark.parametrize("doc,env,words", [
    (_doc(vehicle={"engage": "autopilot"}), {}, ["[vehicle] engage must be one of pilot, auto", "'autopilot'"]),
    (_doc(vehicle={"baud": "fast"}), {}, ["[vehicle] baud must be an integer"]),
    (_doc(vehicle={"connect": "tcp:nohost"}), {}, ["bad connection URL"]),
    (_doc(vehicle={"colour": "red"}), {}, ["[vehicle] colour is not a known key"]),
    (_doc(mqtt={"password": "hunter2"}), {}, ["[mqtt] password is not a known key", "use password_file"]),
    (_doc(mqtt={"url": "mqtt://hexa1:hunter2@broker:1883"}), {}, ["url carries a password", "password_file"]),
    (_doc(mqtt={"tls_ca_file": "/etc/ca.pem"}), {}, ["tls_ca_file needs an mqtts:// url"]),
    (_doc(runs={"keep": 0}), {}, ["[runs] keep must be in [1, 100000] (got 0)"]),
    (_doc(engines={"n": 6}), {}, ["unknown section [engines]"]),
    (_doc(vehicle={"takeoff_alt_m": 5.0}), {}, ["takeoff_alt_m", "only with engage = \"auto\""]),
    ({"vehicle": MINIMAL["vehicle"]}, {}, ["nothing to fly"]),
    ({"mqtt": MINIMAL["mqtt"]}, {}, ["[vehicle] is missing"]),
    (MINIMAL, {"FLIGHTCTL_RUNS_KEEP": "many"}, ["environment: FLIGHTCTL_RUNS_KEEP must be an integer"]),
    (MINIMAL, {"FLIGHTCTL_MQTT_PASSWORD": "hunter2"}, ["FLIGHTCTL_MQTT_PASSWORD is not a known key",
                                                       "FLIGHTCTL_MQTT_PASSWORD_FILE"]),
    (MINIMAL, {"FLIGHTCTL_VEHICLE_FETCH_ULOG": "maybe"}, ["must be true or false"]),
    (_doc(foxglove={"listen": "0.0.0.0:http"}), {}, ["[foxglove] listen", "the port must be a number"]),
    (_doc(foxglove={"port": 8765}), {}, ["[foxglove] port is not a known key"]),
    (MINIMAL, {"FLIGHTCTL_FOXGLOVE_LISTEN": "99999"}, ["[foxglove] listen", "0-65535"]),
    (_doc(runs={"mcap": "yes"}), {}, ["[runs] mcap must be true or false"]),
])
def test_a_bad_config_is_one_line(doc, env, words):
    with pytest.raises(ConfigError) as err:
        parse_config(doc, env, "flightctl.toml")
    text = str(err.value)
    assert "\n" not in text and all(w in text for w in words), text
    assert "hunter2" not in text  # a secret never echoed


def test_unreadable_files_are_one_line(tmp_path):
    assert "no such file" in str(pytest.raises(ConfigError, load_config, tmp_path / "none.toml", {}).value)
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\n")
    assert "not valid TOML" in str(pytest.raises(ConfigError, load_config, bad, {}).value)
    cfg = tmp_path / "c.toml"
    cfg.write_text('[vehicle]\nconnect = "udpin://0.0.0.0:14540"\ngains = "hexa960"\n[mqtt]\n'
                   f'url = "mqtt://a@b:1883"\nvehicle_id = "a"\npassword_file = "{tmp_path / "missing"}"\n')
    text = str(pytest.raises(ConfigError, load_config, cfg, {}).value)
    assert "[mqtt] password_file" in text and "cannot read" in text and "\n" not in text


def test_serve_refuses_a_bad_config_with_exit_2_before_it_touches_anything(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[vehicle]\nconnect = "udpin://0.0.0.0:14540"\ngains = "hexa960"\nengage = "sometimes"\n')
    r = subprocess.run([sys.executable, "-m", "flightctl", "serve", "--config", str(cfg)], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "engage must be one of pilot, auto" in r.stderr
    assert not (tmp_path / "runs").exists()


def test_the_shipped_unit_passes_systemd_analyze_verify(tmp_path):
    analyze, flightctl = shutil.which("systemd-analyze"), shutil.which("flightctl")
    if analyze is None:
        pytest.skip("systemd-analyze not installed (Debian's systemd package)")
    assert flightctl is not None, "the package's flightctl entry point is not on PATH"
    text = (REPO / "systemd" / "flightctl.service").read_text()
    assert "ExecStart=/usr/local/bin/flightctl serve --config /etc/flightctl/flightctl.toml" in text
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "TimeoutStopSec=", "SupplementaryGroups=dialout",
                 "AmbientCapabilities=CAP_SYS_NICE", "StateDirectory=flightctl"):
        assert line in text, line
    # verify needs the command to exist: this machine's flightctl stands in for /usr/local/bin's
    unit = tmp_path / "flightctl.service"
    unit.write_text(text.replace("/usr/local/bin/flightctl", flightctl))
    r = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stderr.strip() == "", r.stderr  # not even a warning (an unknown key is one)
    unit.write_text(text.replace("/usr/local/bin/flightctl", flightctl).replace("WatchdogSec", "WatchdogSecs"))
    r = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert "Unknown key" in r.stderr  # (the check above can fail)


# -- systemd's notify protocol and the watchdog ----------------------------------------------------
def _listen(tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "n.sock"))
    sock.settimeout(0.5)
    return sock


def test_the_notifier_speaks_sd_notify(tmp_path):
    sock = _listen(tmp_path)
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "n.sock"), "WATCHDOG_USEC": "4000000",
                         "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.ping_interval_s == 2.0
    assert n.ready("waiting")
    assert sock.recv(100) == b"READY=1\nSTATUS=waiting"
    n.watchdog()
    assert sock.recv(100) == b"WATCHDOG=1"
    assert SystemdNotifier({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}).ping_interval_s is None  # not ours
    quiet = SystemdNotifier({})
    assert not quiet.enabled and not quiet.ready("x")  # outside systemd: nothing, no error
    sock.close()


def test_the_watchdog_pings_only_while_the_control_loop_ticks(tmp_path):
    """A hung loop (telemetry arriving, no ticks) gets no WATCHDOG=1: systemd kills and restarts it."""
    from flightctl.service import serve

    sock = _listen(tmp_path)
    notifier = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "n.sock"), "WATCHDOG_USEC": "200000"})
    clock = {"now": 1000.0}
    stats = SimpleNamespace(ticks=0)
    app = SimpleNamespace(pacer=SimpleNamespace(stats=stats), tm=SimpleNamespace(heartbeat=None, attitude_wall_s=0.0),
                          supervisor=SimpleNamespace(state=SimpleNamespace(value="waiting")))
    service = SimpleNamespace(notifier=notifier, app=app, ready=True, _status="", flights=[], clock=lambda: clock["now"],
                              cfg=SimpleNamespace(vehicle=SimpleNamespace(connect="udp://:14540")))
    service._status_text = lambda a: serve.Service._status_text(service, a)

    async def run(steps: int, ticking: bool):
        task = asyncio.create_task(serve.Service._health(service))
        for _ in range(steps):
            clock["now"] += 0.1
            app.tm.attitude_wall_s = clock["now"]  # the vehicle talks
            stats.ticks += int(ticking)
            await asyncio.sleep(0.06)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)

    def pings() -> int:
        n = 0
        while True:
            try:
                n += sock.recv(100).count(b"WATCHDOG=1")
            except socket.timeout:
                return n

    asyncio.run(run(20, ticking=True))  # (the socket is not read meanwhile: the notifier must not block)
    assert pings() >= 5
    asyncio.run(run(20, ticking=False))
    assert pings() <= 1  # (at most the first, on ticks seen before the hang)
    sock.close()
