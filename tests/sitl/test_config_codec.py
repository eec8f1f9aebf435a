"""Vehicle-file validation and the pure MAVLink codec (no sockets)."""

from __future__ import annotations

import math

import pytest

from sitl.mavlink import codec
from sitl.physics import quat
from sitl.mavlink.codec import MAV
from sitl.autopilot.commander import custom_mode_of, mode_of_custom
from sitl.physics.config import DEFAULT_VEHICLE, VehicleFileError, load_vehicle
from sitl.server import SitlOptions


def test_packaged_vehicle_loads_with_paper_mass():
    cfg = load_vehicle()
    assert cfg.body.mass_kg == 5.96
    assert cfg.body.mass_kg + cfg.payload.mass_kg == pytest.approx(10.82)
    assert cfg.body.arm_length_m * 2 == pytest.approx(0.96)
    assert cfg.sensors.rtk_latency_s == 0.2
    assert cfg.sim.physics_rate_hz >= 250
    assert load_vehicle("hexa960") == cfg


@pytest.mark.parametrize("old,new,field", [
    ("mass_kg = 5.96", "mass_kg = -1.0", "body.mass_kg"),
    ("tau_s = 0.06", "tau_s = 0.0", "motors.tau_s"),
    ("inertia_kg_m2 = [0.30, 0.30, 0.55]", "inertia_kg_m2 = [0.30, 0.30]", "body.inertia_kg_m2"),
    ("rtk_latency_s = 0.2", 'rtk_latency_s = "slow"', "sensors.rtk_latency_s"),
    ("gps_fix_type = 6", "gps_fix_type = 6.5", "sensors.gps_fix_type"),
    ("max_thrust_n = 32.0", "max_thrust_n = 32.0\nmax_thrust_kg = 3.0", "motors.max_thrust_kg"),
    ("physics_rate_hz = 400.0", "physics_rate_hz = 100.0", "sim.physics_rate_hz"),
    ("max_thrust_n = 32.0\n", "", "motors.max_thrust_n"),
])
def test_bad_vehicle_file_gives_one_line_error_naming_the_field(tmp_path, old, new, field):
    text = DEFAULT_VEHICLE.read_text()
    assert old in text
    p = tmp_path / "bad.toml"
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(VehicleFileError) as e:
        load_vehicle(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("bad.toml: ") and field in msg, msg


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(VehicleFileError, match="cannot read"):
        load_vehicle(tmp_path / "missing.toml")
    p = tmp_path / "broken.toml"
    p.write_text("[body\nmass_kg = ")
    with pytest.raises(VehicleFileError, match="invalid TOML"):
        load_vehicle(p)
    p.write_text(DEFAULT_VEHICLE.read_text().replace("[drag]", "[dragg]"))
    with pytest.raises(VehicleFileError, match="dragg"):
        load_vehicle(p)


def test_with_changes_is_validated():
    cfg = load_vehicle()
    assert cfg.with_changes(body={"mass_kg": 7.0}).body.mass_kg == 7.0
    with pytest.raises(VehicleFileError, match="body.mass_kg"):
        cfg.with_changes(body={"mass_kg": 0.0})


def test_px4_custom_modes():
    assert custom_mode_of("OFFBOARD") == 393216
    assert custom_mode_of("AUTO.LOITER") == (4 << 16) | (3 << 24)
    assert custom_mode_of("AUTO.TAKEOFF") == (4 << 16) | (2 << 24)
    for m in ("MANUAL", "POSCTL", "AUTO.TAKEOFF", "AUTO.LOITER", "AUTO.LAND", "AUTO.RTL",
              "OFFBOARD"):
        assert mode_of_custom(custom_mode_of(m)) == m


def test_instance_offsets_ports_like_px4():
    assert SitlOptions(instance=0).ports() == {"offboard_local": 14580, "offboard_remote": 14540,
                                               "gcs_local": 18570, "gcs_remote": 14550}
    assert SitlOptions(instance=3).ports() == {"offboard_local": 14583, "offboard_remote": 14543,
                                               "gcs_local": 18573, "gcs_remote": 14550}


def test_codec_round_trip_and_hostile_bytes():
    tx = codec.new_mavlink(255, 190)
    rx = codec.new_mavlink(1, 1)
    q = quat.from_euler(0.1, -0.2, 0.3)
    frame = tx.set_attitude_target_encode(1234, 1, 1, 7, q, 0, 0, 0, 0.42).pack(tx)
    msgs, bad, garbage = codec.parse_datagram(rx, frame)
    assert (len(msgs), bad, garbage) == (1, 0, 0)
    assert msgs[0].q == pytest.approx(q, abs=1e-6)
    corrupt = bytearray(frame)
    corrupt[-1] ^= 0xFF
    assert codec.parse_datagram(rx, bytes(corrupt))[1] == 1
    assert codec.parse_datagram(rx, b"\x00\xffnot mavlink at all\xfd\x09")[2] >= 1
    assert codec.parse_datagram(rx, frame[:10])[2] == 1          # torn frame
    # the parser is reset after each datagram: a good frame still decodes
    assert len(codec.parse_datagram(rx, frame)[0]) == 1


def _att(mask=7, q=(1.0, 0.0, 0.0, 0.0), thrust=0.5, rates=(0.0, 0.0, 0.0)):
    tx = codec.new_mavlink(255, 190)
    frame = tx.set_attitude_target_encode(0, 1, 1, mask, q, *rates, thrust).pack(tx)
    return codec.parse_datagram(codec.new_mavlink(), frame)[0][0]


def test_attitude_target_type_mask_and_nan():
    prev_q = quat.from_euler(0.2, 0.0, 0.0)
    q = quat.from_euler(0.0, 0.1, 0.0)
    kind, q_out, thrust, rates = codec.decode_attitude_target(_att(7, q, 0.6), prev_q, 0.3)
    assert kind == "attitude" and q_out == pytest.approx(q, abs=1e-6) and thrust == pytest.approx(0.6)
    assert rates is None
    _, q_out, thrust, _ = codec.decode_attitude_target(_att(7 | 128, q, 0.6), prev_q, 0.3)
    assert q_out == prev_q and thrust == pytest.approx(0.6)         # 128: attitude ignored
    _, q_out, thrust, _ = codec.decode_attitude_target(_att(7 | 64, q, 0.6), prev_q, 0.3)
    assert thrust == 0.3                                            # 64: thrust ignored
    _, _, _, rates = codec.decode_attitude_target(_att(6, q, 0.6, (0.5, 9, 9)), prev_q, 0.3)
    assert rates == pytest.approx((0.5, 0.0, 0.0))
    with pytest.raises(codec.SetpointError) as e:
        codec.decode_attitude_target(_att(7, (math.nan, 0, 0, 0)), prev_q, 0.3)
    assert e.value.counter == "rx_nan"
    with pytest.raises(codec.SetpointError):
        codec.decode_attitude_target(_att(7, q, math.nan), prev_q, 0.3)
    assert codec.decode_attitude_target(_att(7, q, 3.0), prev_q, 0.3)[2] == 1.0  # clamped


def test_position_target_velocity_and_position():
    tx = codec.new_mavlink(255, 190)
    mask = codec.POS_IGNORE_ALL_POS | codec.POS_IGNORE_ALL_ACC | codec.POS_IGNORE_YAW_RATE
    f = tx.set_position_target_local_ned_encode(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
                                                1.0, 2.0, -0.5, 0, 0, 0, 0.3, 0).pack(tx)
    m = codec.parse_datagram(codec.new_mavlink(), f)[0][0]
    assert codec.decode_position_target(m, 0.0) == ("velocity", pytest.approx((1.0, 2.0, -0.5)),
                                                    pytest.approx(0.3))
    f = tx.set_position_target_local_ned_encode(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
                                                math.nan, 0, 0, 0, 0, 0, 0.3, 0).pack(tx)
    with pytest.raises(codec.SetpointError):
        codec.decode_position_target(codec.parse_datagram(codec.new_mavlink(), f)[0][0], 0.0)
    pmask = codec.POS_IGNORE_ALL_VEL | codec.POS_IGNORE_ALL_ACC | codec.POS_IGNORE_YAW
    f = tx.set_position_target_local_ned_encode(0, 1, 1, MAV.MAV_FRAME_LOCAL_NED, pmask, 1, 2, -3,
                                                0, 0, 0, 0, 0, 0, 0, 0).pack(tx)
    kind, pos, vel, yaw = codec.decode_position_target(
        codec.parse_datagram(codec.new_mavlink(), f)[0][0], 0.0)
    assert kind == "position" and pos == pytest.approx((1, 2, -3)) and yaw is None


def test_fast_frames_are_byte_identical_to_pymavlink_and_advance_seq():
    a, b = codec.new_mavlink(3, 1), codec.new_mavlink(3, 1)
    cases = [
        (codec.FAST_ATTITUDE, "attitude_encode", (1234, 0.1, -0.2, 0.3, 0.0, 0.5, 0.0)),
        (codec.FAST_ATTITUDE_QUATERNION, "attitude_quaternion_encode",
         (7, 0.9, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03, (0.0, 0.0, 0.0, 0.0))),
        (codec.FAST_LOCAL_POSITION_NED, "local_position_ned_encode",
         (99, 1.0, -2.0, -5.0, 0.1, 0.0, 0.0)),
        (codec.FAST_GLOBAL_POSITION_INT, "global_position_int_encode",
         (5, 473977420, 85455940, 488000, 5000, 10, -20, 0, 9000)),
        (codec.FAST_SYSTEM_TIME, "system_time_encode", (0, 4180)),
    ]
    for fast, enc, args in cases:
        x = fast.pack(a, *args)
        y = codec.pack(b, getattr(b, enc)(*args))
        assert x == y
    assert a.seq == b.seq == 5


def test_cli_options_map_to_the_vehicle():
    from sitl.cli import build_parser, options_from_args
    from sitl.server import build_autopilot
    args = build_parser().parse_args(["--speed", "max", "--payload-at", "0", "--wind", "4",
                                      "--wind-from", "270", "--gust", "1", "--cg-offset",
                                      "0,0.04,0", "--param", "COM_OF_LOSS_T=0.5",
                                      "--instance", "2"])
    opts = options_from_args(args)
    assert math.isinf(opts.speed) and opts.ports()["offboard_local"] == 14582
    ap = build_autopilot(opts)
    v = ap.vehicle
    assert v.mass_kg == pytest.approx(10.82)
    assert v.wind.steady == pytest.approx((0.0, 4.0, 0.0), abs=1e-9)   # from the west: blows east
    assert v.cg_offset_m == (0.0, 0.04, 0.0)
    assert ap.params["COM_OF_LOSS_T"] == 0.5
    with pytest.raises(ValueError, match="NOPE"):
        build_autopilot(options_from_args(build_parser().parse_args(["--param", "NOPE=1"])))


def test_payload_mass_option_scales_the_payload_inertia():
    from sitl.cli import build_parser, options_from_args
    from sitl.server import build_autopilot
    ap = build_autopilot(options_from_args(build_parser().parse_args(
        ["--payload-at", "0", "--payload-mass", "2.43"])))
    assert ap.vehicle.mass_kg == pytest.approx(5.96 + 2.43)
    assert ap.vehicle.body.inertia_kg_m2[0] == pytest.approx(0.30 + 0.043)


def test_quiet_still_announces_readiness(tmp_path):
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "sitl", "--quiet", "--speed", "max", "--duration",
                          "0.5", "--no-gcs", "--offboard-port", "0", "--bind", "127.0.0.1"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0
    assert out.stdout.startswith("SITL ready") and "stopped" not in out.stdout
