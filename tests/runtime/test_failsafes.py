"""Failsafes of ``flightctl fly`` against the SITL over real UDP: each ends in a safe state
with the flight record intact."""

from __future__ import annotations

import math
import signal

import pytest

from flightctl.mavlink import codec
from flightctl.runtime.flight_control import Limits

from .conftest import gcs_for, read_record
from .udp_proxy import UdpProxy

pytestmark = pytest.mark.sitl


def _free_port() -> int:
    from sitl.runner import free_udp_ports

    return free_udp_ports(1)[0]


def _record_ok(path):
    rows = read_record(path)
    assert rows and rows[-1]["state"] == "done"
    # every row is complete: the writer never left a torn line
    assert all(r["t_s"] != "" for r in rows)
    return rows


def test_telemetry_cut_levels_then_hands_back_to_hold(sitl_factory, fly, tmp_path):
    sitl = sitl_factory()
    port = _free_port()
    with UdpProxy(sitl.client_port, port) as proxy:
        f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "3,0", "--duration", "30",
                url=f"udpin:127.0.0.1:{port}")
        f.wait_for_state("mission")
        gcs = gcs_for(sitl)
        gcs.wait_until(lambda g: g.mode == "OFFBOARD", 20, "OFFBOARD")
        proxy.cut_downlink = True
        code = f.wait(60)
        assert code == 1, f.stderr[-2000:]
        assert "telemetry stale" in f.summary["exit_reason"]
        # the vehicle holds (our LOITER request or its own offboard-loss failsafe), then lands
        gcs.wait_until(lambda g: g.mode in ("AUTO.LOITER", "AUTO.LAND"), 30,
                       "hold after the link loss")
        gcs.close()
    rows = _record_ok(tmp_path / "run" / "flight.csv")
    states = [r["state"] for r in rows]
    assert "failsafe-level" in states
    level = [r for r in rows if r["state"] == "failsafe-level" and r["sent"] == 1.0]
    assert level
    # wings level, reached within the tilt-rate limit like any command (from the mission's last
    # setpoint: a 0.083 rad tilt took two ticks, seen in a fresh-clone CI), then held exactly
    before = [r for r in rows[:rows.index(level[0])] if r["sent"] == 1.0][-1]
    tilts = [math.hypot(r["roll_sp_rad"], r["pitch_sp_rad"]) for r in [before] + level]
    step = Limits().max_tilt_rate_rad_s * 0.02
    assert all(b <= a and a - b <= step + 1e-9 for a, b in zip(tilts, tilts[1:])), tilts[:5]
    reach = math.ceil(tilts[0] / step - 1e-9)
    assert all(r["roll_sp_rad"] == 0.0 and r["pitch_sp_rad"] == 0.0 for r in level[reach:]), tilts[:5]
    # the hand-back holds: level until the heartbeat shows the vehicle out of OFFBOARD (here, with the
    # link cut, never: for handback_stream_s), then nothing more
    handing_back = [r for r in rows if r["state"] == "handing-back" and r["sent"] == 1.0]
    assert handing_back and all(r["roll_sp_rad"] == 0.0 and r["pitch_sp_rad"] == 0.0 for r in handing_back)
    after = rows[rows.index(handing_back[-1]) + 1:]
    assert all(r["sent"] == 0.0 for r in after)


def test_gcs_mode_change_stops_commanding_at_once(sitl_factory, fly, tmp_path):
    sitl = sitl_factory()
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "0,3", "--duration", "30")
    f.wait_for_state("mission")
    gcs = gcs_for(sitl)
    gcs.wait_until(lambda g: g.mode == "OFFBOARD", 20, "OFFBOARD")
    gcs.set_mode("AUTO.LOITER")
    assert f.wait(60) == 3, f.stderr[-2000:]
    assert "mode taken away (AUTO.LOITER)" in f.summary["exit_reason"]
    gcs.wait_until(lambda g: g.mode == "AUTO.LOITER", 10, "LOITER stays")
    gcs.close()
    rows = _record_ok(tmp_path / "run" / "flight.csv")
    start = next(i for i, r in enumerate(rows) if r["state"] == "mission")
    first = next(i for i in range(start, len(rows)) if rows[i]["mode"] != "OFFBOARD")
    assert all(r["sent"] == 0.0 for r in rows[first:])  # not one setpoint after the pilot took over


def test_sigterm_in_flight_holds_lands_and_exits_cleanly(sitl_factory, fly, tmp_path):
    sitl = sitl_factory()
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "3,3", "--duration", "60")
    f.wait_for_state("mission")
    gcs = gcs_for(sitl)
    gcs.wait_until(lambda g: g.mode == "OFFBOARD", 20, "OFFBOARD")
    f.proc.send_signal(signal.SIGTERM)
    assert f.wait(90) == 0, f.stderr[-2000:]
    assert "signal: hold, then land" in f.summary["exit_reason"]
    gcs.wait_until(lambda g: not g.armed, 60, "landed and disarmed")
    gcs.close()
    rows = _record_ok(tmp_path / "run" / "flight.csv")
    assert {"handing-back", "landing"} <= {r["state"] for r in rows}


def test_corrupt_and_hostile_packets_do_not_disturb_the_flight(sitl_factory, fly, tmp_path):
    sitl = sitl_factory()
    port = _free_port()
    other_vehicle = codec.new_mavlink(2, 1)
    other_companion = codec.new_mavlink(1, codec.COMPANION_COMPONENT_ID)  # on our vehicle, not its autopilot
    with UdpProxy(sitl.client_port, port, seed=3) as proxy:
        proxy.corrupt_fraction = 0.05
        proxy.garbage_every = 7
        # 60 s of mission (1-3 s of wall time in lockstep, however fast the machine simulates): the
        # injection below lands inside it
        f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "4,0", "--duration", "60",
                url=f"udpin:127.0.0.1:{port}")
        f.wait_for_state("mission")
        # hostile but well-formed: NaN attitude, an old position from the vehicle's autopilot id,
        # HEARTBEATs from another vehicle and from another component of ours claiming OFFBOARD is over,
        # and a 99 m/s position from that other component
        spoof = codec.MAV.MAVLink(None, srcSystem=1, srcComponent=1)
        proxy.inject += [spoof.attitude_encode(1, float("nan"), 0, 0, 0, 0, 0).pack(spoof),
                         spoof.local_position_ned_encode(1, 0, 0, 0, 99.0, 0, 0).pack(spoof),
                         other_vehicle.heartbeat_encode(2, 12, 1, 0, 4).pack(other_vehicle),
                         other_companion.heartbeat_encode(2, 12, 1, 0, 4).pack(other_companion),
                         other_companion.local_position_ned_encode(10**7, 0, 0, 0, 99.0, 0, 0).pack(other_companion)]
        code = f.wait(120)
    assert code == 0, f.stdout + f.stderr[-2000:]
    summary = f.summary
    assert summary["link"]["rx_bad"] > 10 and summary["out_of_order"] >= 1
    assert proxy.corrupted > 10
    rows = _record_ok(tmp_path / "run" / "flight.csv")
    mission = [r for r in rows if r["state"] == "mission" and isinstance(r["vn_mps"], float)]
    assert max(abs(r["vn_mps"]) for r in mission) < 6.0  # the spoofed 99 m/s never reached the loop
    tail = mission[-100:]
    assert abs(sum(r["vn_mps"] for r in tail) / len(tail) - 4.0) < 0.15


def test_tilt_saturated_too_long_hands_back_to_hold(sitl_factory, fly, tmp_path):
    """A target the tilt limit cannot reach: saturated for > 3 s -> hold, not a runaway."""
    sitl = sitl_factory()
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "15,0", "--duration", "7", "--max-tilt", "0.15")
    code = f.wait(120)
    assert code == 1, f.stdout + f.stderr[-2000:]
    assert "tilt saturated for more than 3 s" in f.summary["exit_reason"]
    rows = _record_ok(tmp_path / "run" / "flight.csv")
    mission = [r for r in rows if r["state"] == "mission" and r["sent"] == 1.0]
    assert mission and max(abs(r["pitch_sp_rad"]) for r in mission) <= 0.15 + 1e-9
    assert mission[-1]["t_s"] - mission[0]["t_s"] < 6.0  # handed back before the 7 s mission ended


def test_kill_9_mid_flight_the_vehicle_fails_safe_and_the_record_reads_to_its_last_flush(sitl_factory, fly, tmp_path):
    """No hand-back at all: the SITL's own offboard-loss failsafe (COM_OF_LOSS_T) must hold the vehicle,
    and the record must read whole up to the last flush (rows reach the file whole, twice a second)."""
    import csv

    sitl = sitl_factory()
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "3,0", "--duration", "60")
    f.wait_for_state("mission")
    gcs = gcs_for(sitl)
    try:
        gcs.wait_until(lambda g: g.mode == "OFFBOARD", 20, "OFFBOARD")
        f.proc.send_signal(signal.SIGKILL)
        f.proc.wait(10)
        gcs.wait_until(lambda g: g.mode != "OFFBOARD", 15, "the vehicle's offboard-loss failsafe")
        assert gcs.armed and gcs.mode in ("AUTO.LOITER", "AUTO.LAND", "POSCTL"), gcs.modes_seen
    finally:
        gcs.close()
    with open(tmp_path / "run" / "flight.csv", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = list(reader)
    assert rows and all(len(r) == len(header) for r in rows), "a torn row"
    states = [r[header.index("state")] for r in rows]
    assert "mission" in states and states[-1] != "done"  # it died in flight: no final row, nothing torn either
