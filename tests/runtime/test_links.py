"""Every connection URL form a MAVSDK or pymavlink user types flies the SITL, and flightctl is a
correct MAVLink citizen on it: the vehicle's system id, component 191, and a sequence number
that advances by one per frame (0 loss by pymavlink's own count of the flight's tlog)."""

from __future__ import annotations

import os

import pytest

from flightctl.mavlink import codec

from .conftest import read_record
from .stream_relay import StreamRelay

pytestmark = pytest.mark.sitl

# a 2 s hover after a 2 m take-off: armed, OFFBOARD entered, setpoints streamed, handed back to Hold (no landing)
MISSION = 'name = "link-check"\n[[segment]]\nkind = "hold"\nduration_s = 2\n'
AIRBORNE = ("--takeoff", "2", "--no-land")


def _free_tcp_port() -> int:
    from sitl.runner import free_tcp_port

    return free_tcp_port()


def _fly_over(sitl, fly, tmp_path, url, *args):
    mission = tmp_path / "mission.toml"
    mission.write_text(MISSION)
    f = fly(sitl, tmp_path / "run", "--mission", str(mission), *AIRBORNE, *args, url=url)
    code = f.wait(90)
    assert code == 0, f.stderr[-3000:]
    assert f.summary["exit_reason"] == "mission complete"
    rows = read_record(tmp_path / "run" / "flight.csv")
    assert any(r["mode"] == "OFFBOARD" and r["sent"] == 1.0 for r in rows), "OFFBOARD was never entered"
    return f


def _tlog_sources(path):
    """The flight's tlog read with pymavlink: {(sys, comp): [seq, ...]}."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    seqs: dict[tuple[int, int], list[int]] = {}
    while (msg := log.recv_match()) is not None:
        if msg.get_type() != "BAD_DATA":
            seqs.setdefault((msg.get_srcSystem(), msg.get_srcComponent()), []).append(msg.get_seq())
    return seqs


def _mavloss_total(path, system_id: int, component_id: int) -> tuple[int, int]:
    """pymavlink's own loss count for one sender (its mavloss tool, what users run on a tlog):
    (packets, lost). (The vehicle's frames may really be lost: UDP drops them when a busy
    receiver's socket buffer is full; ours are logged as they leave.)"""
    import re
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavloss", "--dialect", "common", "--sysid",
                        str(system_id), "--compid", str(component_id), str(path)],
                       capture_output=True, text=True, timeout=120)
    m = re.search(r"Total \[.*\]: (\d+) packets, (\d+) lost", r.stdout)
    assert m, r.stdout + r.stderr
    return int(m.group(1)), int(m.group(2))


def _assert_consecutive(seqs: list[int]) -> None:
    gaps = [(a, b) for a, b in zip(seqs, seqs[1:]) if b != (a + 1) % 256]
    assert not gaps, f"{len(gaps)} gaps, first {gaps[:3]}"


@pytest.mark.parametrize("form", ["udp://:{client}", "udpin://127.0.0.1:{client}", "udpin:127.0.0.1:{client}",
                                  "udpout://127.0.0.1:{sitl}", "udpout:127.0.0.1:{sitl}"])
def test_udp_forms_fly_and_the_tlog_shows_no_lost_frames(sitl_factory, fly, tmp_path, form):
    sitl = sitl_factory(gcs=False)
    url = form.format(client=sitl.client_port, sitl=sitl.sitl_port)
    f = _fly_over(sitl, fly, tmp_path, url)
    assert (f.summary["system_id"], f.summary["component_id"]) == (sitl.system_id, 191)
    sources = _tlog_sources(tmp_path / "run" / "flight.tlog")
    ours = sources[(sitl.system_id, codec.COMPANION_COMPONENT_ID)]
    assert len(ours) > 100  # heartbeats, commands and every setpoint
    _assert_consecutive(ours)
    packets, lost = _mavloss_total(tmp_path / "run" / "flight.tlog", sitl.system_id, codec.COMPANION_COMPONENT_ID)
    assert packets == len(ours) and lost == 0


def test_system_and_component_ids_can_be_chosen(sitl_factory, fly, tmp_path):
    sitl = sitl_factory(gcs=False)
    f = _fly_over(sitl, fly, tmp_path, f"udpin://127.0.0.1:{sitl.client_port}", "--system-id", "42",
                  "--component-id", "196", "--target-system", str(sitl.system_id))
    assert (f.summary["system_id"], f.summary["component_id"], f.summary["vehicle_system_id"]) == (42, 196, 1)
    sources = _tlog_sources(tmp_path / "run" / "flight.tlog")
    assert (42, 196) in sources and (sitl.system_id, 191) not in sources
    _assert_consecutive(sources[(42, 196)])


@pytest.mark.parametrize("form", ["tcp://127.0.0.1:{port}", "tcpout:127.0.0.1:{port}"])
def test_tcp_client_forms_fly(sitl_factory, fly, tmp_path, form):
    """flightctl connects out, as to mavlink-router's or ArduPilot SITL's TCP server."""
    sitl = sitl_factory(gcs=False)
    with StreamRelay(sitl.client_port, "tcp-server") as relay:
        _fly_over(sitl, fly, tmp_path, form.format(port=relay.tcp_port))
        assert relay.frames_to_sitl > 100 and relay.bytes_to_client > 10_000


@pytest.mark.parametrize("form", ["tcpin://127.0.0.1:{port}", "tcpin:127.0.0.1:{port}"])
def test_tcp_server_forms_fly(sitl_factory, fly, tmp_path, form):
    """flightctl listens; the vehicle side (a router) connects in."""
    sitl = sitl_factory(gcs=False)
    port = _free_tcp_port()
    with StreamRelay(sitl.client_port, "tcp-client", connect_port=port) as relay:
        _fly_over(sitl, fly, tmp_path, form.format(port=port))
        assert relay.frames_to_sitl > 100


@pytest.mark.parametrize("form,args", [("serial://{dev}:921600", ()), ("serial:{dev}:57600", ("--flow-control", "rtscts")),
                                       ("{dev}", ("--baud", "921600"))])
def test_serial_forms_fly_over_a_tty(sitl_factory, fly, tmp_path, form, args):
    """A pseudo-terminal is a real tty: pyserial opens and configures it like /dev/ttyACM0."""
    sitl = sitl_factory(gcs=False)
    with StreamRelay(sitl.client_port, "pty") as relay:
        assert os.path.exists(relay.device)
        _fly_over(sitl, fly, tmp_path, form.format(dev=relay.device), *args)
        assert relay.frames_to_sitl > 100


def test_unopenable_serial_device_is_one_line(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "flightctl", "fly", "--connect", "serial:///dev/does-not-exist:921600",
                        "--out", str(tmp_path / "run"), "--no-live"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot open /dev/does-not-exist" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_two_flights_leave_two_run_folders(sitl_factory, tmp_path):
    """`flightctl fly` without --out: each flight gets its own runs/<time>-fly/ (a tlog is never
    appended to, a record never overwritten)."""
    import subprocess
    import sys

    mission = tmp_path / "mission.toml"
    mission.write_text(MISSION)
    for _ in range(2):
        sitl = sitl_factory(gcs=False)
        r = subprocess.run([sys.executable, "-m", "flightctl", "fly", "--connect", sitl.pymavlink_url, "--gains",
                            "sitl_hexa960", "--clock", "lockstep", "--mission", str(mission), *AIRBORNE, "--no-live",
                            "--json"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
    folders = sorted((tmp_path / "runs").iterdir())
    assert len(folders) == 2 and all(f.name.split("-", 2)[-1].startswith("fly") for f in folders), folders
    sizes = [(f / "flight.tlog").stat().st_size for f in folders]
    assert all(s > 10_000 for s in sizes)
    for f in folders:  # one flight per record: the vehicle's clock never jumps back within it
        t = [r["vehicle_time_s"] for r in read_record(f / "flight.csv")]
        assert len(t) > 50 and all(b >= a for a, b in zip(t, t[1:]))
