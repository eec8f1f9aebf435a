"""Lockstep exactness, a plain pymavlink (mavutil) client, velocity offboard, input fuzzing."""

from __future__ import annotations

import math
import os
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sitl.mavlink import codec
from sitl.autopilot.commander import custom_mode_of
from sitl.runner import free_udp_ports
from sitl.server import SitlOptions, SitlServer


def _relocks_one_period_per_setpoint(c) -> None:
    """Streaming again, the client's setpoints lock the SITL: one period per setpoint."""
    c.streaming = True
    c._send_setpoint()
    c.step()
    a = c.step()
    b = c.step()
    assert b - a == 20


@pytest.mark.sitl
def test_lockstep_advances_one_period_per_setpoint_and_waits(lockstep_sitl):
    sitl, c = lockstep_sitl
    c.run_for(0.1)
    stamps = []
    for _ in range(25):
        stamps.append(c.step())
    steps = {b - a for a, b in zip(stamps, stamps[1:])}
    assert steps == {20}, steps                       # exactly --lockstep-period per setpoint
    # no setpoint: the SITL must not advance for lockstep_timeout (0.2 s wall) ...
    c.streaming = False
    c.step()                                          # batch for the last setpoint sent
    t_stalled = c.time_boot_ms
    t0 = time.monotonic()
    got = []
    while time.monotonic() - t0 < 0.1:
        for m in c._recv(0.02):
            c._on(m)
            got.append(m)
    assert c.time_boot_ms == t_stalled, "advanced without a setpoint"
    # ... then it free-runs at --speed (max) so sim-time failsafes still happen
    while time.monotonic() - t0 < 0.6:
        for m in c._recv(0.05):
            c._on(m)
    assert c.time_boot_ms > t_stalled + 1000
    _relocks_one_period_per_setpoint(c)  # a setpoint locks it again


@pytest.mark.sitl
def test_a_poweroff_heartbeat_from_the_stepping_client_releases_lockstep_at_once(sitl_factory):
    """A companion that ends says so in its last HEARTBEAT (MAV_STATE_POWEROFF): the SITL free-runs at
    once instead of waiting out its lockstep timeout (here 60 s, so only the release can free it)."""
    from sitl.client import LockstepClient

    sitl = sitl_factory(speed="max", lockstep=True, gcs=False, lockstep_timeout_s=60.0)
    with LockstepClient(sitl.client_port, sitl.system_id) as c:
        c.wait_connected()
        c.run_for(0.2)
        c.streaming = False
        c.step()
        t_stalled = c.time_boot_ms
        c.send(c.mav.heartbeat_encode(codec.MAV.MAV_TYPE_ONBOARD_CONTROLLER, codec.MAV.MAV_AUTOPILOT_INVALID, 0, 0,
                                      codec.MAV.MAV_STATE_POWEROFF))
        t0 = time.monotonic()
        while c.time_boot_ms < t_stalled + 2000 and time.monotonic() - t0 < 20.0:
            for m in c._recv(0.05):
                c._on(m)
        assert c.time_boot_ms >= t_stalled + 2000, "still waiting for a setpoint after the client's POWEROFF"
        _relocks_one_period_per_setpoint(c)  # setpoints that come after it lock it again


@pytest.mark.sitl
def test_lockstep_extra_replies_to_a_batch_do_not_advance_time(lockstep_sitl):
    """A client that answers twice per batch (stamped with the batch time) stays in step."""
    sitl, c = lockstep_sitl
    c.run_for(0.1)
    stamps = []
    sp = c.setpoint

    def late_reply(stamp_ms):            # the second reply to the previous batch, arriving late
        c.send(c.mav.set_attitude_target_encode(stamp_ms, 1, 1, 7, sp[1], 0, 0, 0, sp[2]))

    prev = c.step()
    for _ in range(30):
        c.streaming = False
        t = c.step()                     # wait for the next batch without answering yet
        late_reply(prev)                 # stale: stamped with the previous batch time
        time.sleep(0.005)                # (wall) let the SITL see it alone before the real one
        c.streaming = True
        c._send_setpoint()               # the real reply, stamped t
        stamps.append(t)
        prev = t
    assert {b - a for a, b in zip(stamps, stamps[1:])} == {20}
    # a reply stamped 1 ms early (a client truncating 4.18 s * 1000 to 4179) still releases
    for _ in range(10):
        c.streaming = False
        t = c.step()
        c.send(c.mav.set_attitude_target_encode(t - 1, 1, 1, 7, sp[1], 0, 0, 0, sp[2]))
        stamps.append(t)
    c.streaming = True
    t_last = c.step()
    assert t_last - stamps[-1] == 20


@pytest.mark.sitl
def test_a_timesync_stamped_with_the_batch_releases_a_step_without_a_setpoint(lockstep_sitl):
    """A client with nothing to command (before OFFBOARD, after the hand-back) answers each batch
    with a TIMESYNC request stamped with its time: one period per answer, none for a stale one,
    and the vehicle's own TIMESYNC reply echoes the stamp."""
    sitl, c = lockstep_sitl
    c.run_for(0.1)
    c.streaming = False
    t = c.step()
    stamps = [t]
    for _ in range(20):
        c.send(c.mav.timesync_encode(0, t * 1_000_000))
        t = c.step()
        stamps.append(t)
    assert {b - a for a, b in zip(stamps, stamps[1:])} == {20}, stamps
    assert c.last["TIMESYNC"].ts1 == stamps[-2] * 1_000_000 and c.last["TIMESYNC"].tc1 > 0
    c.send(c.mav.timesync_encode(0, (t - 20) * 1_000_000))  # a stale answer: the batch before
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.1:  # (wall) well inside the 0.2 s lockstep timeout
        for m in c._recv(0.02):
            c._on(m)
    assert c.time_boot_ms == t, "a stale TIMESYNC advanced time"
    c.send(c.mav.timesync_encode(0, t * 1_000_000))
    assert c.step() == t + 20


@pytest.mark.sitl
def test_plain_pymavlink_mavutil_client_flies_in_lockstep(sitl_factory):
    """The pymavlink way users write it: mavutil connection, recv_match, *_send helpers."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    sitl = sitl_factory(speed="max", lockstep=True, gcs=False)
    m = mavutil.mavlink_connection(sitl.pymavlink_url, source_system=255, source_component=190)
    try:
        assert m.wait_heartbeat(timeout=5) is not None
        q_level = (1.0, 0.0, 0.0, 0.0)
        q_roll = tuple(__import__("sitl.physics.quat", fromlist=["from_euler"]).from_euler(
            math.radians(10), 0.0, 0.0))
        q, thrust = q_level, 0.0
        state, east0, east, t_ms, acks = "settle", None, None, 0, {}
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and state != "done":
            msg = m.recv_match(blocking=True, timeout=2.0)
            assert msg is not None, "SITL stopped talking"
            kind = msg.get_type()
            if kind == "COMMAND_ACK":
                acks[msg.command] = msg.result
            elif kind == "LOCAL_POSITION_NED":
                east = msg.y
                z = msg.z
            elif kind == "SYSTEM_TIME":                  # end of a lockstep batch
                t_ms = msg.time_boot_ms
                m.mav.set_attitude_target_send(t_ms, 1, 1, 7, q, 0, 0, 0, thrust)
                if state == "settle" and t_ms >= 1200:
                    m.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 5.0,
                                         mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
                    m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                            0, 1, 0, 0, 0, 0, 0, 0)
                    state = "arming"
                elif state == "arming" and acks.get(400) == 0:
                    m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0,
                                            0, math.nan, math.nan, math.nan, math.nan)
                    state = "takeoff"
                elif state == "takeoff" and acks.get(22) == 0 and east is not None and z < -4.7:
                    q, thrust = q_roll, 0.305 / math.cos(math.radians(10))
                    cm = custom_mode_of("OFFBOARD")
                    m.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1,
                                            (cm >> 16) & 0xFF, 0, 0, 0, 0, 0)
                    state, east0, t_ob = "offboard", east, t_ms
                elif state == "offboard" and t_ms >= t_ob + 2000:
                    assert acks.get(176) == 0
                    q, thrust = q_level, 0.305
                    state = "done"
        assert state == "done"
        print(f"\nmavutil lockstep: east moved {east - east0:+.2f} m in 2 s at 10 deg roll")
        assert east - east0 > 0.8
    finally:
        m.close()


@pytest.mark.sitl
def test_velocity_offboard_over_udp(lockstep_sitl):
    sitl, c = lockstep_sitl
    c.run_for(1.2)
    c.set_param("MIS_TAKEOFF_ALT", 5.0)
    assert c.arm() == 0 and c.takeoff() == 0
    assert c.wait_until(lambda c: c.position_ned_m[2] < -4.6, 15.0)
    c.setpoint = ("velocity", (2.0, -1.0, 0.0), 0.0)
    assert c.set_mode("OFFBOARD") == 0
    c.run_for(8.0)
    v = c.last["LOCAL_POSITION_NED"]
    print(f"\nvelocity offboard: v = ({v.vx:+.2f}, {v.vy:+.2f}, {v.vz:+.2f}) m/s, target (2, -1, 0)")
    assert v.vx == pytest.approx(2.0, abs=0.25) and v.vy == pytest.approx(-1.0, abs=0.25)
    assert abs(v.vz) < 0.3


# ---------------------------------------------------------------------------------- fuzzing
@pytest.fixture(scope="module")
def inproc_server():
    """A SitlServer driven by hand (no thread): feed datagrams, call _service/_advance."""
    ports = free_udp_ports(2)
    srv = SitlServer(SitlOptions(speed=math.inf, bind_host="127.0.0.1",
                                 offboard_local_port=ports[0], offboard_remote_port=ports[1],
                                 gcs_remote_port=None, quiet=True))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", ports[1]))
    tx.setblocking(False)
    yield srv, tx, ("127.0.0.1", ports[0])
    tx.close()
    srv.close()


def _deliver(srv, tx, dest, datagrams):
    for d in datagrams:
        tx.sendto(d, dest)
    time.sleep(0.002)                 # loopback delivery; not simulated time
    srv._service()
    srv._advance(0.01)
    while True:                       # drain the replies so the socket never fills
        try:
            tx.recvfrom(65535)
        except BlockingIOError:
            break


_tx_mav = codec.new_mavlink(255, 190)
_floats = st.floats(allow_nan=True, allow_infinity=True, width=32)


@st.composite
def _hostile_message(draw):
    kind = draw(st.sampled_from(["att", "pos", "cmd", "param", "raw"]))
    if kind == "raw":
        return draw(st.binary(min_size=0, max_size=600))
    if kind == "att":
        m = _tx_mav.set_attitude_target_encode(
            draw(st.integers(0, 2**32 - 1)), draw(st.integers(0, 255)), draw(st.integers(0, 255)),
            draw(st.integers(0, 255)), [draw(_floats) for _ in range(4)], draw(_floats),
            draw(_floats), draw(_floats), draw(_floats))
    elif kind == "pos":
        m = _tx_mav.set_position_target_local_ned_encode(
            0, 1, 1, draw(st.integers(0, 255)), draw(st.integers(0, 65535)),
            *[draw(_floats) for _ in range(11)])
    elif kind == "cmd":
        m = _tx_mav.command_long_encode(
            draw(st.sampled_from([0, 1])), 1,
            draw(st.sampled_from([400, 176, 22, 21, 20, 511, 512, 520, 410, 0, 65535])), 0,
            *[draw(_floats) for _ in range(7)])
    else:
        m = _tx_mav.param_set_encode(1, 1, draw(st.sampled_from(
            [b"COM_OF_LOSS_T", b"SIM_MASS_KG", b"NOPE", b"MPC_XY_VEL_MAX", b""])), draw(_floats),
            draw(st.integers(0, 10)))
    data = bytearray(m.pack(_tx_mav))
    if draw(st.booleans()) and len(data) > 12:         # sometimes flip a byte
        i = draw(st.integers(0, len(data) - 1))
        data[i] ^= draw(st.integers(1, 255))
    return bytes(data)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e30])
def test_non_finite_command_params_are_denied_not_raised(inproc_server, value):
    srv, tx, dest = inproc_server
    before = srv.drop_counters()
    for cmd in (400, 176, 22, 21, 20, 511, 512, 520, 410, 65535):
        _deliver(srv, tx, dest, [_tx_mav.command_long_encode(1, 1, cmd, 0, *([value] * 7))
                                 .pack(_tx_mav)])
    after = srv.drop_counters()
    assert after["rx_handler_error"] == before["rx_handler_error"], srv.last_handler_error
    assert srv.v.state.pos_ned_m[2] <= 0.0 and math.isfinite(srv.v.state.pos_ned_m[2])


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(batch=st.lists(_hostile_message(), min_size=1, max_size=6))
def test_hostile_input_never_crashes_the_simulation(inproc_server, batch):
    srv, tx, dest = inproc_server
    errors0 = srv.drop_counters()["rx_handler_error"]
    _deliver(srv, tx, dest, batch)
    assert srv.drop_counters()["rx_handler_error"] == errors0, srv.last_handler_error
    s = srv.v.state
    assert all(math.isfinite(x) for x in (*s.pos_ned_m, *s.vel_ned_mps, *s.q))
    assert srv.v.state.pos_ned_m[2] <= 0.0


def _scripted_flight(sitl_factory, seed: int) -> list:
    """Takeoff, a 10 deg roll in OFFBOARD, all in lockstep; returns every LOCAL_POSITION_NED."""
    from sitl.client import LockstepClient
    sitl = sitl_factory(speed="max", lockstep=True, gcs=False, seed=seed, lockstep_timeout_s=3.0,
                        extra_args=["--gust", "1.0", "--wind", "3"])
    track = []

    class Recording(LockstepClient):
        def _on(self, m):
            if m.get_type() == "LOCAL_POSITION_NED":
                track.append((m.time_boot_ms, m.x, m.y, m.z, m.vx, m.vy))
            return super()._on(m)

    with Recording(sitl.client_port) as c:
        c.wait_connected()
        c.run_for(1.2)
        c.set_param("MIS_TAKEOFF_ALT", 4.0)
        assert c.arm() == 0 and c.takeoff() == 0
        c.run_for(7.0)
        c.attitude_setpoint(math.radians(10.0), 0.0, 0.0, 0.31)
        assert c.set_mode("OFFBOARD") == 0
        c.run_for(2.0)
    return sorted(set(track))


@pytest.mark.sitl
def test_lockstep_runs_are_reproducible_from_the_seed(sitl_factory):
    a = _scripted_flight(sitl_factory, seed=11)
    b = _scripted_flight(sitl_factory, seed=11)
    c = _scripted_flight(sitl_factory, seed=12)
    assert len(a) > 200 and a[0][0] < 100          # locked from t = 0
    assert a == b                                  # bit-identical telemetry, same seed
    assert a != c                                  # another seed: other noise and gusts
