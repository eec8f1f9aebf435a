"""Runtime pieces without sockets: codec, URLs, missions, flight control, flight record."""

import csv
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from flightctl.mavlink import codec
from flightctl.mavlink.link import LinkError, MavlinkLink, parse_url
from flightctl.mission import MissionError, constant_velocity, mission_from_dict
from flightctl.runtime.flight_control import FlightControl, Limits, TickInput
from flightctl.runtime.record import COLUMNS, FlightRecord

from ..conftest import csv_rows


@given(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-3.1, 3.1))
def test_quaternion_round_trip(roll, pitch, yaw):
    q = codec.quaternion_from_euler(roll, pitch, yaw)
    assert math.isclose(sum(v * v for v in q), 1.0, rel_tol=1e-12)
    assert codec.euler_from_quaternion(q) == pytest.approx((roll, pitch, yaw), abs=1e-9)


def test_px4_modes():
    assert codec.px4_custom_mode("OFFBOARD") == 393216
    assert codec.px4_custom_mode("AUTO.LOITER") == (4 << 16) | (3 << 24)
    for name in ("MANUAL", "POSCTL", "OFFBOARD", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.LAND", "AUTO.RTL"):
        assert codec.px4_mode_name(codec.px4_custom_mode(name)) == name
    assert codec.px4_mode_name(99 << 16).startswith("UNKNOWN")


def test_attitude_target_frame_decodes():
    mav = codec.new_mavlink()
    frame = codec.frame(mav, codec.attitude_target(1234, 1, 0.1, -0.2, 0.3, 0.55))
    parser = codec.new_mavlink()
    (msg,) = parser.parse_buffer(frame)
    assert msg.get_type() == "SET_ATTITUDE_TARGET" and msg.type_mask == 7 and msg.time_boot_ms == 1234
    assert codec.euler_from_quaternion(msg.q) == pytest.approx((0.1, -0.2, 0.3), abs=1e-6)
    assert msg.thrust == pytest.approx(0.55)
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 191) and msg.target_component == 1


def test_frames_advance_the_sequence_number_and_wrap():
    """pymavlink's pack() alone stamps the same number every time; frame() advances it."""
    mav = codec.new_mavlink(7, 191)
    parser = codec.new_mavlink()
    seqs = [parser.parse_buffer(codec.frame(mav, codec.heartbeat()))[0].get_seq() for _ in range(300)]
    assert seqs == [k % 256 for k in range(300)]


def test_decode_drops_nan_and_foreign_systems():
    mav = codec.new_mavlink()
    parser = codec.new_mavlink()
    (att,) = parser.parse_buffer(mav.attitude_encode(10, math.nan, 0, 0, 0, 0, 0).pack(mav))
    assert codec.decode(att) is None
    (pos,) = parser.parse_buffer(mav.local_position_ned_encode(20, 1, 2, -3, 4, 5, 6).pack(mav))
    assert codec.decode(pos) == codec.LocalPosition(0.02, 1, 2, -3, 4, 5, 6)
    assert codec.decode(pos, vehicle_system_id=7) is None  # from another system, not the vehicle's


@pytest.mark.parametrize("url,expected", [
    # MAVSDK's forms
    ("udp://:14540", ("udpin", "0.0.0.0", 14540)), ("udpin://0.0.0.0:14540", ("udpin", "0.0.0.0", 14540)),
    ("udpin://:14540", ("udpin", "0.0.0.0", 14540)), ("udpout://10.0.0.2:14580", ("udpout", "10.0.0.2", 14580)),
    ("tcp://127.0.0.1:5760", ("tcpout", "127.0.0.1", 5760)), ("tcpout://127.0.0.1:5760", ("tcpout", "127.0.0.1", 5760)),
    ("tcpin://0.0.0.0:5760", ("tcpin", "0.0.0.0", 5760)),
    # pymavlink's forms
    ("udpin:0.0.0.0:14540", ("udpin", "0.0.0.0", 14540)), ("udp:127.0.0.1:14550", ("udpin", "127.0.0.1", 14550)),
    ("udpout:127.0.0.1:14580", ("udpout", "127.0.0.1", 14580)), ("tcp:localhost:5760", ("tcpout", "localhost", 5760)),
    ("tcpin:0.0.0.0:5760", ("tcpin", "0.0.0.0", 5760)), ("tcpout:localhost:5760", ("tcpout", "localhost", 5760)),
])
def test_network_urls(url, expected):
    ep = parse_url(url)
    assert (ep.kind, ep.host, ep.port) == expected


@pytest.mark.parametrize("url,baud,expected", [
    ("serial:///dev/ttyACM0:921600", None, ("/dev/ttyACM0", 921600)),
    ("serial:/dev/ttyUSB0:57600", None, ("/dev/ttyUSB0", 57600)),
    ("serial:///dev/ttyACM0", 460800, ("/dev/ttyACM0", 460800)),
    ("/dev/ttyACM0", None, ("/dev/ttyACM0", 115200)), ("/dev/ttyACM0", 921600, ("/dev/ttyACM0", 921600)),
    ("/dev/ttyS1,57600", None, ("/dev/ttyS1", 57600)),
])
def test_serial_urls(url, baud, expected):
    ep = parse_url(url, baud)
    assert (ep.kind, ep.device, ep.baud) == ("serial", *expected)


@pytest.mark.parametrize("url", ["14540", "udpin:0.0.0.0", "udpin:host:99999", "ftp:x:1", "serial:ttyUSB0",
                                 "udpout://:14580", "tcp://:5760", "/dev/ttyACM0,fast", "udp://host:port"])
def test_bad_urls(url):
    with pytest.raises(LinkError, match="bad connection URL"):
        parse_url(url)


async def test_link_speaks_as_the_vehicles_companion_with_consecutive_sequence_numbers():
    """udpout to a plain socket: frames carry component 191, the vehicle's system id once known
    (or the one given), and a sequence number that advances by one per frame sent."""
    import asyncio
    import socket

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    parser = codec.new_mavlink()
    try:
        for fixed, expected_sys in ((None, 42), (200, 200)):
            link = MavlinkLink(f"udpout://127.0.0.1:{sink.getsockname()[1]}", lambda m, t: None, system_id=fixed)
            await link.open()
            msgs = []

            async def drain():
                await asyncio.sleep(0.05)
                while True:
                    try:
                        msgs.extend(parser.parse_buffer(sink.recv(65535)) or [])
                    except BlockingIOError:
                        return

            for _ in range(150):
                link.send(codec.heartbeat())
            await drain()
            link.follow_vehicle(42)
            for _ in range(150):
                link.send(codec.attitude_target(0, 42, 0.0, 0.0, 0.0, 0.5))
            await drain()
            link.close()
            assert len(msgs) == 300 and link.counters.tx_messages == 300
            assert [m.get_seq() for m in msgs] == [k % 256 for k in range(300)]
            assert {m.get_srcComponent() for m in msgs} == {191}
            assert {m.get_srcSystem() for m in msgs[150:]} == {expected_sys}
            assert {m.get_srcSystem() for m in msgs[:150]} == {fixed or 1}
    finally:
        sink.close()


def test_udpin_link_sends_nothing_before_the_vehicle_speaks():
    link = MavlinkLink("udpin://127.0.0.1:14999", lambda m, t: None)  # never opened
    assert link.send(codec.heartbeat()) is False and link.tx.seq == 0 and link.counters.tx_no_peer == 1


def test_link_counts_garbage_and_keeps_parsing():
    got = []
    link = MavlinkLink("udpin:127.0.0.1:1", lambda m, t: got.append(m.get_type()))
    mav = codec.new_mavlink()
    good = mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF
    for data in (b"\xfd\xff\xff garbage", bytes(corrupt), b"\x00" * 300, good):
        link.feed(data)
    assert got == ["HEARTBEAT"] and link.counters.rx_bad >= 2


def test_mission_targets_and_errors():
    m = mission_from_dict({"name": "t", "segment": [
        {"kind": "velocity", "duration_s": 2, "velocity_ned_mps": [5, 0]},
        {"kind": "sine", "duration_s": 4, "axis": "east", "amplitude_mps": 2, "period_s": 4},
        {"kind": "hold", "duration_s": 1}]})
    assert m.duration_s == 7
    assert m.target(1.0) == (5.0, 0.0)
    assert m.target(3.0) == pytest.approx((0.0, 2.0))
    assert m.target(6.5) == (0.0, 0.0) and m.target(99) == (0.0, 0.0)
    assert constant_velocity(1, 2, 3).target(1) == (1.0, 2.0)
    bad = [({"segment": []}, "at least one"),
           ({"segment": [{"kind": "warp", "duration_s": 1}]}, "kind must be"),
           ({"segment": [{"kind": "hold"}]}, "duration_s is missing"),
           ({"segment": [{"kind": "velocity", "duration_s": 1, "velocity_ned_mps": [50, 0]}]}, "must be in"),
           ({"segment": [{"kind": "velocity", "duration_s": 1, "velocity_ned_mps": [1]}]}, "[north, east]"),
           ({"segment": [{"kind": "hold", "duration_s": 1, "speed": 3}]}, "not used by kind"),
           ({"segment": [{"kind": "sine", "duration_s": 1, "axis": "up", "amplitude_mps": 1, "period_s": 2}]}, "axis")]
    for doc, msg in bad:
        with pytest.raises(MissionError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            mission_from_dict(doc, "m.toml")


def _inp(**kw):
    base = dict(roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0, vn_mps=0.0, ve_mps=0.0, vd_mps=0.0, z_m=-5.0,
                velocity_fresh=True, target_vn_mps=0.0, target_ve_mps=0.0)
    base.update(kw)
    return TickInput(**base)


def test_heading_frame_mapping(paper_design):
    """North target with yaw 90 deg (facing east) is a move to the vehicle's left: negative roll."""
    fc = FlightControl(paper_design)
    fc.engage(_inp(yaw_rad=math.pi / 2))
    out = fc.tick(_inp(yaw_rad=math.pi / 2, target_vn_mps=3.0))
    assert out.target_right_mps == pytest.approx(-3.0) and abs(out.target_fwd_mps) < 1e-12
    assert out.roll_sp_rad < 0 and abs(out.pitch_sp_rad) < 1e-9
    fc = FlightControl(paper_design)
    fc.engage(_inp())
    out = fc.tick(_inp(target_vn_mps=3.0))
    assert out.pitch_sp_rad < 0  # nose down to go forward
    assert out.yaw_sp_rad == 0.0


def test_tilt_and_rate_limits(paper_design):
    fc = FlightControl(paper_design, limits=Limits(max_tilt_rad=0.3, max_tilt_rate_rad_s=2.0))
    fc.engage(_inp())
    prev = 0.0
    for _ in range(50):
        out = fc.tick(_inp(target_vn_mps=20.0, target_ve_mps=20.0))
        tilt = math.hypot(out.roll_sp_rad, out.pitch_sp_rad)
        assert tilt <= 0.3 + 1e-12
        assert abs(tilt - prev) <= 2.0 * 0.02 + 1e-9
        prev = tilt
    assert out.tilt_limited


def test_altitude_hold_learns_a_heavier_vehicle(paper_design):
    """On a point mass whose real hover thrust is 0.55 (payload) with a 0.30 guess, the
    climb-rate integrator finds the hover thrust and the altitude comes back."""
    fc = FlightControl(paper_design, hover_thrust=0.30)
    z, vz, dt = -5.0, 0.0, 0.02
    fc.engage(_inp(z_m=z))
    for _ in range(int(40 / dt)):
        out = fc.tick(_inp(z_m=z, vd_mps=vz))
        accel_down = 9.80665 * (1.0 - out.thrust_norm / 0.55)
        vz += accel_down * dt
        z += vz * dt
    assert abs(z + 5.0) < 0.05
    assert fc.hover_thrust == pytest.approx(0.55, rel=0.02)


def test_missing_velocity_samples_are_predicted_across(paper_design):
    """PX4 sends LOCAL_POSITION_NED at ~30 Hz: ticks without a fresh sample must not jump."""
    fc = FlightControl(paper_design)
    fc.engage(_inp())
    outs = [fc.tick(_inp(vn_mps=0.0, velocity_fresh=(k % 3 != 2), target_vn_mps=2.0)).pitch_sp_rad for k in range(30)]
    assert np.all(np.isfinite(outs)) and np.max(np.abs(np.diff(outs))) <= 4.0 * 0.02 + 1e-9


def test_record_columns_and_flush(tmp_path):
    import time

    rec = FlightRecord(tmp_path / "f.csv", flush_interval_s=0.5)
    rec.write({"t_s": 0.0, "roll_rad": 0.1, "not_a_column": 5}, now_s=0.0)
    # the first row wakes the writer thread: readable by another process before close (read as
    # csv_rows does: a DictReader on the growing file once took the first row for the header)
    def whole(rows: list[dict]) -> bool:  # the header and every field of the first row
        return bool(rows) and list(rows[0]) == list(COLUMNS) and None not in rows[0].values()

    deadline = time.monotonic() + 10
    while not whole(rows := csv_rows(tmp_path / "f.csv")) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert whole(rows) and rows[0]["roll_rad"] == "0.1", rows[:1]
    rec.write({"t_s": 0.1}, now_s=0.1)
    rec.close()
    assert len(list(csv.DictReader(open(tmp_path / "f.csv")))) == 2
    assert COLUMNS[:10] == ("t_s", "roll_rad", "pitch_rad", "yaw_rad", "roll_sp_rad", "pitch_sp_rad", "vn_mps",
                            "ve_mps", "vd_mps", "airborne")


def test_an_rtk_jump_is_refused_by_the_innovation_gate():
    """A velocity the vehicle cannot have reached in one period is a jump of the fix, not motion:
    the filter predicts across it; ordinary innovations (model mismatch, noise) pass. (The SITL's
    gains trust RTK: R_v = 0.02; the paper's R_v = 10 trusts the model, and its gate is ~19 m/s.)"""
    from flightctl.design import design
    from flightctl.gains import load_gains
    from flightctl.runtime.flight_control import velocity_gate_mps

    d = design(load_gains("sitl_hexa960"))
    fc = FlightControl(d)
    fc.engage(_inp())
    gate = velocity_gate_mps(d)
    assert gate == 1.0  # 6 sigma of the innovation is below the 1 m/s floor
    for _ in range(20):
        assert not fc.tick(_inp(vn_mps=0.3)).velocity_gated  # a biased fix is not a jump
    before = fc.forward.estimate[2]
    jumped = fc.tick(_inp(vn_mps=0.3 + 2.5 * gate))
    assert jumped.velocity_gated and fc.gated_samples == 1
    assert abs(fc.forward.estimate[2] - before) < 0.05  # the estimate did not follow the jump
    assert not fc.tick(_inp(vn_mps=0.3)).velocity_gated


@pytest.mark.parametrize("to", ["pid", "lqr-ismc", "rmismc"])
def test_changing_the_law_in_flight_is_bumpless(paper_design, to):
    """A `controller` command: the next setpoint continues the last one (within the tilt-rate
    limit), whatever law flew before."""
    fc = FlightControl(paper_design)
    fc.engage(_inp())
    for _ in range(60):
        out = fc.tick(_inp(pitch_rad=-0.05, roll_rad=0.03, target_vn_mps=2.0, vn_mps=0.5))
    new = fc.switched(to, _inp(pitch_rad=-0.05, roll_rad=0.03, vn_mps=0.5))
    nxt = new.tick(_inp(pitch_rad=-0.05, roll_rad=0.03, target_vn_mps=2.0, vn_mps=0.5))
    step = math.hypot(nxt.roll_sp_rad - out.roll_sp_rad, nxt.pitch_sp_rad - out.pitch_sp_rad)
    assert new.kind == to and step <= 4.0 * 0.02 + 1e-9, step
    assert new.hover_thrust == pytest.approx(fc.hover_thrust) and new.z_hold_m == fc.z_hold_m


def test_attitude_segments_parse_scale_round_trip_and_fly_open_loop(paper_design):
    from flightctl.leash import mission_reach_m
    from flightctl.mission import mission_to_dict, velocity_command_problem

    doc = {"name": "doublet", "segment": [{"kind": "attitude", "duration_s": 0.5, "tilt_rad": [0.1, 0.0]},
                                          {"kind": "attitude", "duration_s": 0.5, "tilt_rad": [-0.1, 0.0]},
                                          {"kind": "hold", "duration_s": 2.0}]}
    m = mission_from_dict(doc, "doublet")
    assert m.attitude_target(0.25) == (0.1, 0.0) and m.attitude_target(0.75) == (-0.1, 0.0)
    assert m.attitude_target(1.5) is None and m.target(0.25) == (0.0, 0.0)
    assert mission_from_dict(mission_to_dict(m)) == m
    assert m.scaled(tilt=2.0).segments[0].tilt_rad == (0.2, 0.0)
    assert m.scaled(velocity=2.0).segments[0].tilt_rad == (0.1, 0.0)
    # the leash's worst case: both tilts add speed (g tan 0.1 x 1 s ~ 1 m/s), the vehicle a metre out
    assert 0.5 < mission_reach_m(m, 0.5) < 3.0
    assert "not with --px4-velocity" in velocity_command_problem(m, True)
    assert velocity_command_problem(m, False) is None
    for bad, why in ((dict(tilt_rad=[0.7, 0.0]), "tilt_rad"), (dict(tilt_rad=[0.5, 0.5]), "at most"),
                     (dict(tilt_rad=[0.1]), "forward, right"), (dict(duration_s=6.0), "duration_s")):
        seg = {"kind": "attitude", "duration_s": 0.5, "tilt_rad": [0.1, 0.0], **bad}
        with pytest.raises(MissionError, match=why):
            mission_from_dict({"segment": [seg]}, "bad")
    # flown: the tilt of the held heading (yaw 90 deg: forward is east), within the tilt-rate limit,
    # and the law restarted on the command just sent, so it takes over from there
    fc = FlightControl(paper_design, limits=Limits(max_tilt_rad=0.5, max_tilt_rate_rad_s=4.0))
    inp = _inp(yaw_rad=math.pi / 2)
    fc.engage(inp)
    outs = [fc.open_loop(inp, 0.1, 0.0) for _ in range(3)]
    assert outs[0].pitch_sp_rad == pytest.approx(-0.08) and outs[-1].pitch_sp_rad == pytest.approx(-0.1)
    assert all(o.roll_sp_rad == 0.0 for o in outs)
    after = fc.tick(inp)
    assert abs(after.pitch_sp_rad - (-0.1)) <= 4.0 * fc.dt_s + 1e-9  # no jump when the law takes over



def test_the_measured_tilt_is_taken_into_the_held_heading_frame():
    """The heading 0.2 rad off the held one (a weak motor's yaw torque): a tilt straight along the held
    forward axis is measured as part pitch, part roll; the axis loops see it as forward tilt alone."""
    from flightctl.design import design
    from flightctl.gains import load_gains

    fc = FlightControl(design(load_gains("sitl_hexa960_feedforward")), "rmismc", hover_thrust=0.3)
    fc.engage(TickInput(0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -5.0, True, 0.0, 0.0))
    d = 0.2
    f_actual, r_actual = math.cos(d) * 0.1, -math.sin(d) * 0.1  # (0.1, 0) of the held frame, seen from yaw 0.7
    inp = TickInput(r_actual, -f_actual, 0.5 + d, 0.0, 0.0, 0.0, -5.0, True, 0.0, 0.0)
    assert fc.tilt_held_frame(inp) == pytest.approx((0.1, 0.0), abs=1e-12)
    level = TickInput(0.02, -0.03, 0.5 + 2 * math.pi, 0.0, 0.0, 0.0, -5.0, True, 0.0, 0.0)  # the same heading, wrapped
    assert fc.tilt_held_frame(level) == pytest.approx((0.03, 0.02), abs=1e-12)
