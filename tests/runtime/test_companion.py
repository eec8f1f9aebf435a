"""flightctl as a companion computer among others on real UDP against the SITL: a ground station on
the same link, a signed link, two vehicles on one port, and a crash inside the runtime."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time

import pytest

from flightctl.exits import ExitCode
from flightctl.mavlink import codec
from flightctl.mavlink.gcs import GroundStation
from flightctl.mavlink.signing import MAVLINK_EPOCH_S

from .conftest import REPO, SITL_GAINS, gcs_for, read_record

pytestmark = pytest.mark.sitl


def _free_udp_port() -> int:
    from sitl.runner import free_udp_ports

    return free_udp_ports(1)[0]


def _tlog_frames(path):
    """(unix time, raw frame) of every frame in a tlog."""
    data = path.read_bytes()
    parser = codec.new_mavlink()
    out, i = [], 0
    while i + 8 < len(data):
        (usec,) = struct.unpack(">Q", data[i:i + 8])
        i += 8
        if data[i] == 0xFD:  # MAVLink 2: 10-byte header, payload, CRC, and the signature if flagged
            length = 10 + data[i + 1] + 2 + (13 if data[i + 2] & codec.MAV.MAVLINK_IFLAG_SIGNED else 0)
        else:  # MAVLink 1
            length = 6 + data[i + 1] + 2
        frame = data[i:i + length]
        i += length
        msgs = parser.parse_buffer(frame) or [None]
        out.append((usec / 1e6, frame, msgs[0]))
    return out


def test_a_ground_station_on_the_same_link_sees_the_vehicle_and_its_hold_ends_the_flight(sitl_factory, fly, tmp_path):
    sitl = sitl_factory(gcs=False)  # the vehicle's only link goes through flightctl
    port = _free_udp_port()
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "3,0", "--duration", "60",
            "--gcs", f"udpout://127.0.0.1:{port}")
    with GroundStation(f"udpin://127.0.0.1:{port}", sitl.system_id) as gcs:
        gcs.wait_until(lambda g: g.mode == "OFFBOARD", 60, "OFFBOARD, as the GCS sees it")
        gcs.wait_until(lambda g: g.tm.position is not None and g.tm.attitude is not None, 5, "position and attitude")
        assert (sitl.system_id, 1, "HEARTBEAT") in gcs.heard  # the vehicle, as if directly connected
        assert (sitl.system_id, codec.COMPANION_COMPONENT_ID, "HEARTBEAT") in gcs.heard  # and its companion
        time.sleep(0.5)  # (wall) let the flight run a little under OFFBOARD
        assert gcs.set_mode("AUTO.LOITER"), "the vehicle did not accept the GCS's mode change"
        code = f.wait(60)
        gcs.wait_until(lambda g: g.mode == "AUTO.LOITER", 10, "Hold, as the GCS asked")
        assert gcs.armed
    assert code == ExitCode.TAKEN_OVER, f.stderr[-2000:]
    assert f.summary["exit_reason"] == "mode taken away (AUTO.LOITER): stopped commanding"
    # from the GCS: its heartbeats and the mode command; to it: the vehicle's whole stream
    assert f.summary["gcs_link"]["rx_messages"] >= 2 and f.summary["gcs_link"]["tx_messages"] > 1000
    rows = read_record(tmp_path / "run" / "flight.csv")
    first_hold = next(i for i, r in enumerate(rows) if r["state"] == "mission" and r["mode"] != "OFFBOARD"
                      or r["state"] == "handing-back")
    assert all(r["sent"] == 0.0 for r in rows[first_hold:])
    # flightctl silent afterwards: every setpoint in the tlog is one the record shows sent before the hold
    ours = [m for _, _, m in _tlog_frames(tmp_path / "run" / "flight.tlog")
            if m is not None and m.get_type() == "SET_ATTITUDE_TARGET" and m.get_srcComponent() == 191]
    assert len(ours) == sum(int(r["sent"]) for r in rows)


def _key(tmp_path, name="key.bin") -> tuple[bytes, str]:
    key = os.urandom(32)
    path = tmp_path / name
    path.write_bytes(key)
    return key, str(path)


def test_a_signed_flight_completes_with_proper_signatures(sitl_factory, fly, tmp_path):
    key, keyfile = _key(tmp_path)
    sitl = sitl_factory(gcs=False, extra_args=["--signing-key", keyfile])
    f = fly(sitl, tmp_path / "run", "--takeoff", "3", "--velocity", "2,0", "--duration", "3", "--signing-key", keyfile)
    assert f.wait(120) == 0, f.stderr[-2000:]
    assert f.summary["exit_reason"] == "mission complete"
    assert f.summary["link"]["rx_unsigned"] == 0 and f.summary["link"]["rx_bad_signature"] == 0
    frames = [(t, fr) for t, fr, m in _tlog_frames(tmp_path / "run" / "flight.tlog")
              if m is not None and m.get_srcComponent() == 191]
    assert len(frames) > 100
    stamps = []
    for unix_s, fr in frames:
        assert fr[0] == 0xFD and fr[2] & 1, "flightctl's frames are signed"
        link_id = fr[-13]
        ts = int.from_bytes(fr[-12:-6], "little")
        assert link_id == 0
        assert abs(MAVLINK_EPOCH_S + ts / 1e5 - unix_s) < 5.0  # wall-clock time, 10 us units since 2015
        stamps.append(ts)
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    # flightctl's last word is a HEARTBEAT saying it is going away, and the lockstep SITL free-runs on it
    # at once (a release, not a timeout after a second of waiting for the next setpoint)
    last = [m for _, _, m in _tlog_frames(tmp_path / "run" / "flight.tlog") if m is not None
            and m.get_srcComponent() == 191][-1]
    assert last.get_type() == "HEARTBEAT" and last.system_status == codec.MAV.MAV_STATE_POWEROFF
    sitl.__exit__(None, None, None)
    sitl._drain.join(5)
    summary_line = next(line for line in sitl.output_lines if line.startswith("SITL stopped"))
    assert "'lockstep_releases': 1" in summary_line and "'lockstep_timeouts': 0" in summary_line, summary_line


def test_unsigned_frames_are_ignored_by_a_signing_vehicle_and_by_a_signing_flightctl(sitl_factory, fly, tmp_path):
    _, keyfile = _key(tmp_path)
    hold = tmp_path / "hold.toml"
    hold.write_text('name = "ground"\n[[segment]]\nkind = "hold"\nduration_s = 2\n')
    # flightctl unsigned, the vehicle signing: its commands never take effect (arming is never answered).
    # Never locked (no answer of flightctl's is valid), the vehicle runs at real time: at full speed a
    # slow flightctl could see seconds of it pass with no drop report (seen once on a fresh machine)
    signing_sitl = sitl_factory(gcs=False, speed=1, extra_args=["--signing-key", keyfile])
    f = fly(signing_sitl, tmp_path / "unsigned", "--mission", str(hold), "--takeoff", "3", "--arm-timeout", "2")
    assert f.wait(120) == ExitCode.NOT_FLOWN, f.stderr[-2000:]
    # never acknowledged: the newest word from the vehicle is its count of unsigned frames dropped
    assert "arming refused for 2 s: rx drop unsig=" in f.summary["exit_reason"]
    signing_sitl.__exit__(None, None, None)
    signing_sitl._drain.join(5)
    summary_line = next(line for line in signing_sitl.output_lines if line.startswith("SITL stopped"))
    assert "'rx_unsigned': 0" not in summary_line and "rx_unsigned" in summary_line, summary_line
    # flightctl signing, the vehicle not: flightctl hears no vehicle at all
    plain_sitl = sitl_factory(gcs=False)
    f = fly(plain_sitl, tmp_path / "signing", "--mission", str(hold), "--signing-key", keyfile,
            "--connect-timeout", "3")
    assert f.wait(60) == ExitCode.NOT_FLOWN, f.stderr[-2000:]
    assert "waiting for a HEARTBEAT" in f.summary["exit_reason"] and f.summary["vehicle_system_id"] is None
    assert f.summary["link"]["rx_unsigned"] > 20 and f.summary["link"]["rx_messages"] == 0


def test_target_system_picks_one_of_two_vehicles_on_one_port(sitl_factory, fly, tmp_path):
    one = sitl_factory()
    two = sitl_factory(instance=1, extra_args=["--offboard-remote-port", str(one.client_port)])
    assert two.system_id == 2
    gcs_one, gcs_two = gcs_for(one), gcs_for(two)
    try:
        f = fly(one, tmp_path / "run", "--takeoff", "3", "--velocity", "2,0", "--duration", "3",
                "--target-system", "2")
        assert f.wait(120) == 0, f.stderr[-2000:]
        assert f.summary["vehicle_system_id"] == 2 and f.summary["system_id"] == 2
        assert "OFFBOARD" in gcs_two.modes_seen and not gcs_one.armed and "OFFBOARD" not in gcs_one.modes_seen
    finally:
        gcs_one.close()
        gcs_two.close()


def test_a_crash_in_the_control_loop_hands_back_to_hold(sitl_factory, tmp_path, monkeypatch):
    """In process: the control law raises in flight; the flight ends the safe way, logged, exit 5."""
    from flightctl.gains import load_gains
    from flightctl.runs import fly
    from flightctl.runtime.flight_control import FlightControl
    from flightctl.runtime.options import FlyOptions
    from flightctl.mission import constant_velocity

    sitl = sitl_factory()
    calls = {"n": 0}
    real_tick = FlightControl.tick

    def failing_tick(self, inp):
        calls["n"] += 1
        if calls["n"] == 100:  # two seconds into the mission
            raise ZeroDivisionError("injected fault")
        return real_tick(self, inp)

    monkeypatch.setattr(FlightControl, "tick", failing_tick)
    opts = FlyOptions(url=sitl.pymavlink_url, clock="lockstep", takeoff_alt_m=3.0, record_dir=tmp_path / "run")
    with gcs_for(sitl) as gcs:
        summary = fly(opts, load_gains(SITL_GAINS), constant_velocity(2.0, 0.0, 20.0))
        assert summary["exit_code"] == ExitCode.INTERNAL_ERROR and summary["exit_status"] == "INTERNAL_ERROR"
        assert "internal error in control (ZeroDivisionError: injected fault)" in summary["exit_reason"]
        gcs.wait_until(lambda g: g.mode == "AUTO.LOITER" and g.armed, 10, "the autopilot's hold")
    log = (tmp_path / "run" / "error.log").read_text()
    assert "Traceback" in log and "injected fault" in log
    rows = read_record(tmp_path / "run" / "flight.csv")
    assert "mission" in {r["state"] for r in rows} and rows[-1]["state"] == "done"  # the record is whole


def test_exceptions_in_a_message_consumer_go_to_error_log_and_past_a_few_end_the_flight(sitl_factory, tmp_path,
                                                                                        monkeypatch):
    """In process: the GPS_RAW_INT consumer raises once the vehicle is up; each traceback is in
    error.log (never a silent bad-frame count), and the sixth ends the flight the safe way (exit 5)."""
    from flightctl.gains import load_gains
    from flightctl.mavlink import telemetry
    from flightctl.mission import constant_velocity
    from flightctl.runs import fly
    from flightctl.runtime.options import FlyOptions

    sitl = sitl_factory()
    real = telemetry.TelemetryReader._gps

    def failing_gps(self, value, arrival_s):
        if self.tm.position is not None and self.tm.position.z_m < -2.5:
            raise KeyError("injected consumer bug")
        return real(self, value, arrival_s)

    monkeypatch.setitem(telemetry._HANDLERS, codec.GpsVelocity, failing_gps)
    opts = FlyOptions(url=sitl.pymavlink_url, clock="lockstep", takeoff_alt_m=3.0, record_dir=tmp_path / "run")
    with gcs_for(sitl) as gcs:
        summary = fly(opts, load_gains(SITL_GAINS), constant_velocity(2.0, 0.0, 20.0))
        gcs.wait_until(lambda g: g.mode in ("AUTO.LOITER", "AUTO.LAND") and g.armed, 10, "the autopilot's hold")
    assert summary["exit_code"] == ExitCode.INTERNAL_ERROR, summary["exit_reason"]
    assert "6 exceptions in message consumers" in summary["exit_reason"] and "GPS_RAW_INT" in summary["exit_reason"]
    assert summary["link"]["consumer_errors"] >= 6 and summary["link"]["rx_bad"] == 0
    log = (tmp_path / "run" / "error.log").read_text()
    assert log.count("consumer of GPS_RAW_INT") == summary["link"]["consumer_errors"]
    assert "Traceback" in log and "injected consumer bug" in log
    assert read_record(tmp_path / "run" / "flight.csv")[-1]["state"] == "done"
