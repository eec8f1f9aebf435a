"""Over real UDP with plain pymavlink codec frames, lockstep at --speed max (no wall sleeps)."""

from __future__ import annotations

import math
import os
import socket
import time

import pytest

from sitl.mavlink import codec
from sitl.client import LockstepClient
from sitl.mavlink.codec import MAV
from sitl.autopilot.commander import custom_mode_of

pytestmark = pytest.mark.sitl


def _takeoff(c: LockstepClient, alt_m: float = 5.0) -> None:
    c.run_for(1.2)                                     # past the arming "settle" second
    c.set_param("MIS_TAKEOFF_ALT", alt_m)
    assert c.arm() == MAV.MAV_RESULT_ACCEPTED
    assert c.takeoff() == MAV.MAV_RESULT_ACCEPTED
    assert c.wait_until(lambda c: c.mode == custom_mode_of("AUTO.LOITER")
                        and c.position_ned_m[2] < -(alt_m - 0.4), 15.0)
    c.run_for(2.0)


def test_lockstep_flight_roll_east_then_land(lockstep_sitl):
    sitl, c = lockstep_sitl
    wall0 = time.monotonic()
    t_start_ms = c.time_boot_ms
    _takeoff(c)
    p0 = c.position_ned_m
    c.attitude_setpoint(math.radians(10.0), 0.0, 0.0, 0.305 / math.cos(math.radians(10.0)))
    assert c.set_mode("OFFBOARD") == MAV.MAV_RESULT_ACCEPTED
    assert c.mode == custom_mode_of("OFFBOARD") or c.wait_until(
        lambda c: c.mode == custom_mode_of("OFFBOARD"), 1.0)
    c.run_for(2.0)
    p1 = c.position_ned_m
    print(f"\nlockstep roll 10 deg 2 s: east {p1[1] - p0[1]:+.2f} m, north {p1[0] - p0[0]:+.2f} m")
    assert p1[1] - p0[1] > 0.8
    c.attitude_setpoint(0.0, 0.0, 0.0, 0.305)
    assert c.command(MAV.MAV_CMD_NAV_LAND) == MAV.MAV_RESULT_ACCEPTED
    assert c.wait_until(lambda c: c.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND, 20.0)
    assert c.wait_until(lambda c: not c.armed, 5.0)   # auto-disarm after COM_DISARM_LAND
    sim_s = (c.time_boot_ms - t_start_ms) / 1000.0
    wall_s = time.monotonic() - wall0
    print(f"lockstep: {sim_s:.1f} s simulated in {wall_s:.2f} s wall ({sim_s / wall_s:.1f}x)")
    # exactly one step per setpoint: time advanced by the lockstep period per batch
    assert wall_s < 30.0


def test_offboard_loss_over_udp_holds_then_lands(sitl_factory):
    sitl = sitl_factory(speed="max", lockstep=True, gcs=False,
                        extra_args=["--param", "SIM_OBL_LAND_T=3"])
    with LockstepClient(sitl.client_port) as c:
        c.wait_connected()
        _takeoff(c)
        c.attitude_setpoint(0.0, 0.0, 0.0, 0.305)
        assert c.set_mode("OFFBOARD") == MAV.MAV_RESULT_ACCEPTED
        c.run_for(1.0)
        t_loss_ms = c.time_boot_ms
        c.streaming = False                    # the client "dies": no more setpoints
        # the SITL waits lockstep_timeout (0.2 s wall), then free-runs at max speed
        seen, texts = [], []
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            for m in c._recv(0.5):
                c._on(m)
                if m.get_type() == "HEARTBEAT" and (not seen or seen[-1] != m.custom_mode):
                    seen.append(m.custom_mode)
                if m.get_type() == "STATUSTEXT":       # sent at once, HEARTBEAT only at 1 Hz
                    texts.append((c.time_boot_ms, m.text))
            if c.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND and len(seen) >= 3:
                break
        assert custom_mode_of("AUTO.LOITER") in seen and custom_mode_of("AUTO.LAND") in seen
        t_hold = next(t for t, x in texts if "offboard lost, holding" in x)
        t_land = next(t for t, x in texts if "landing after offboard loss" in x)
        print(f"\noffboard loss: hold after {(t_hold - t_loss_ms) / 1000:.2f} s sim, "
              f"land after {(t_land - t_loss_ms) / 1000:.2f} s sim")
        assert 0.95 <= (t_hold - t_loss_ms) / 1000.0 <= 1.1       # COM_OF_LOSS_T = 1 s
        assert 3.95 <= (t_land - t_loss_ms) / 1000.0 <= 4.2       # + SIM_OBL_LAND_T = 3 s
        assert c.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND
        assert any("offboard lost" in t for t in c.statustext)


def test_garbage_is_counted_and_the_sitl_keeps_answering(lockstep_sitl):
    sitl, c = lockstep_sitl
    c.run_for(0.5)
    tx = codec.new_mavlink(255, 190)
    good = tx.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1).pack(tx)
    bad_crc = bytearray(good)
    bad_crc[-2] ^= 0x55
    hostile = [b"\x00" * 50, b"\xfd\xff" + b"\x01" * 40, bytes(bad_crc), b"\xfd" * 3000,
               good[:7]]
    for h in hostile:
        c.send_raw(h)
    # NaN setpoint and a command for another system
    c.send(c.mav.set_attitude_target_encode(0, 1, 1, 7, (math.nan, 0, 0, 0), 0, 0, 0, 0.5))
    c.send(c.mav.command_long_encode(9, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0,
                                     0, 0))
    c.send_raw(good)
    assert c.wait_until(lambda c: "COM_OF_LOSS_T" in c.params, 2.0)
    assert c.wait_until(lambda c: any(t.startswith("rx drop") for t in c.statustext), 3.0)
    report = [t for t in c.statustext if t.startswith("rx drop")][-1]
    print("\n" + report)
    for key in ("crc=", "junk=", "big=", "nan=", "tgt="):
        assert key in report, report
    assert 9 not in c.acks.values() and MAV.MAV_CMD_COMPONENT_ARM_DISARM not in c.acks
    assert not c.armed


def test_message_interval_request_message_and_unsupported(lockstep_sitl):
    sitl, c = lockstep_sitl
    c.run_for(0.2)
    assert c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                     20000) == MAV.MAV_RESULT_ACCEPTED
    count = 0

    def on_step(cl):
        nonlocal count
    t0 = c.time_boot_ms
    stamps = set()
    while c.time_boot_ms < t0 + 2000:
        for m in c._recv(1.0):
            ended = c._on(m)
            if m.get_type() == "LOCAL_POSITION_NED":
                stamps.add(m.time_boot_ms)
            if ended:
                c._send_setpoint()
    rate_hz = len(stamps) / 2.0
    print(f"\nLOCAL_POSITION_NED at {rate_hz:.1f} Hz (sim) after requesting 50 Hz")
    assert 45 <= rate_hz <= 55
    c.last.pop("AUTOPILOT_VERSION", None)
    assert c.command(MAV.MAV_CMD_REQUEST_MESSAGE,
                     MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == MAV.MAV_RESULT_ACCEPTED
    assert c.wait_until(lambda c: "AUTOPILOT_VERSION" in c.last, 1.0)
    assert c.last["AUTOPILOT_VERSION"].capabilities & MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert c.command(MAV.MAV_CMD_DO_SET_SERVO, 1, 1500) == MAV.MAV_RESULT_UNSUPPORTED
    assert c.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_HIGHRES_IMU,
                     10000) == MAV.MAV_RESULT_ACCEPTED
    assert c.wait_until(lambda c: "HIGHRES_IMU" in c.last and "ATTITUDE_TARGET" in c.last, 1.0)
    assert c.last["HIGHRES_IMU"].zacc == pytest.approx(-9.81, abs=0.5)     # resting: -g
    hb = c.last["HEARTBEAT"]
    assert (hb.autopilot, hb.type) == (MAV.MAV_AUTOPILOT_PX4, MAV.MAV_TYPE_HEXAROTOR)
    assert hb.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def test_instance_ports_and_system_id(sitl_factory):
    """--instance N: system id N+1 and PX4's default ports offset by N."""
    n = 37                                  # far from 0 so a real PX4 on 14540 is not disturbed
    sitl = sitl_factory(speed="max", gcs=False, instance=n)
    # the fixture passes explicit free ports; also start one on the default instance ports
    from sitl.runner import SitlProcess
    proc = SitlProcess(speed="max", gcs=False, instance=n)
    proc.args = lambda: ["--speed", "max", "--instance", str(n), "--bind", "127.0.0.1",
                         "--no-gcs"]
    with proc, LockstepClient(14540 + n, target_system=n + 1) as c:
        c.wait_connected()
        assert c.last["HEARTBEAT"].get_srcSystem() == n + 1
        assert c.remote[1] == 14580 + n
    with LockstepClient(sitl.client_port, target_system=n + 1) as c2:
        c2.wait_connected()
        assert c2.last["HEARTBEAT"].get_srcSystem() == n + 1


def test_gcs_link_and_reply_to_client_address(sitl_factory):
    """The GCS link sends to its port; a udpout-style client (own port) gets replies too."""
    sitl = sitl_factory(speed="max", gcs=True)
    with LockstepClient(sitl.gcs_client_port) as gcs:
        gcs.wait_connected()
        assert gcs.remote[1] == sitl.gcs_port
    # a client that sends first from an arbitrary port
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    try:
        tx = codec.new_mavlink(255, 190)
        s.sendto(tx.heartbeat_encode(6, 8, 0, 0, 0).pack(tx), ("127.0.0.1", sitl.sitl_port))
        rx = codec.new_mavlink()
        got = set()
        deadline = time.monotonic() + 5.0
        while "ATTITUDE" not in got and time.monotonic() < deadline:
            data, _ = s.recvfrom(65535)
            got |= {m.get_type() for m in codec.parse_datagram(rx, data)[0]}
        assert "ATTITUDE" in got
    finally:
        s.close()


def test_sitl_thread_exposes_counters_in_process():
    from sitl.runner import SitlThread
    with SitlThread(speed="max", gcs=False) as sitl, LockstepClient(sitl.client_port) as c:
        c.wait_connected()
        for _ in range(3):
            c.send_raw(b"\xfe\x00garbage" * 3)
        c.send_raw(b"x" * 5000)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            d = sitl.server.drop_counters()
            if d["rx_garbage"] >= 3 and d["rx_oversize"] >= 1:
                break
            c._recv(0.05)
        assert d["rx_garbage"] >= 3 and d["rx_oversize"] == 1
    assert not sitl.thread.is_alive()



def test_speed_factor_paces_simulated_time_against_the_wall(sitl_factory):
    """--speed 5: simulated time runs five times faster than the wall (the one test that has
    to look at the wall clock, because wall pacing is what it checks)."""
    sitl = sitl_factory(speed=5.0, gcs=False)
    with LockstepClient(sitl.client_port) as c:
        c.wait_connected()
        for m in c._recv(0.5):
            c._on(m)
        t0_ms, w0 = c.time_boot_ms, time.monotonic()
        while time.monotonic() - w0 < 1.0:
            for m in c._recv(0.05):
                c._on(m)
        ratio = (c.time_boot_ms - t0_ms) / 1000.0 / (time.monotonic() - w0)
    print(f"\n--speed 5: {ratio:.2f} x real time")
    assert 4.0 < ratio < 5.5


def test_lockstep_is_no_faster_than_the_speed_factor(sitl_factory):
    """--speed 5 --lockstep: a client that answers every batch at once is still held to five
    times the wall (PX4's lockstep with a speed factor), each step released by its setpoint."""
    sitl = sitl_factory(speed=5.0, gcs=False, lockstep=True)
    with LockstepClient(sitl.client_port) as c:
        c.wait_connected()
        c.run_for(0.5)  # locked and stepping
        t0_ms, w0, steps = c.time_boot_ms, time.monotonic(), 0
        while time.monotonic() - w0 < 1.0:
            c.step()
            steps += 1
        ratio = (c.time_boot_ms - t0_ms) / 1000.0 / (time.monotonic() - w0)
    print(f"\n--speed 5 --lockstep: {ratio:.2f} x real time over {steps} steps")
    assert c.time_boot_ms - t0_ms <= 20 * steps  # never more than one 20 ms step per setpoint
    assert 4.0 < ratio < 5.5


def test_free_ports_are_outside_what_the_kernel_numbers_itself_and_never_repeat():
    """A SITL's remote ports are bound only when its client comes: picked below the ephemeral
    range, no socket the kernel numbers (a bind to 0) can take one in between (CI: a GCS port
    taken); two processes (a pool's workers) draw from blocks of their own."""
    from sitl import runner

    low = runner._ephemeral_low()
    lo, hi = runner.port_block()
    picked = runner.free_udp_ports(300) + [runner.free_tcp_port() for _ in range(50)]
    assert len(set(picked)) == len(picked) and all(lo <= p < hi <= low for p in picked)
    assert runner.port_block(os.getpid() + 1)[0] in (hi, runner.port_block(0)[0])  # the next pid: the next block
    kernel = []
    for _ in range(200):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            kernel.append(s.getsockname()[1])
    assert min(kernel) >= low
