"""The pilot engages on the real PX4 (SIH hexacopter): a ground station arms and takes off, flightctl
(``--engage pilot``) streams and waits, the ground station selects OFFBOARD and flightctl flies,
then selects Hold and flightctl lets go (exit 3) with PX4 staying in Hold. flightctl itself never
arms and never changes the mode."""

from __future__ import annotations

import math

from flightctl.exits import ExitCode
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.gcs import GroundStation

from .conftest import Fly, fly_again


def _rows(flight: Fly, state: str) -> list[dict]:
    return [r for r in flight.rows() if r["state"] == state]


def _hovering(rows: list[dict], ticks: int = 25) -> bool:
    """The last ``ticks`` records above 4.5 m and below 0.2 m/s vertically. The pilot engages in a hover:
    in CI one engage came while PX4 was still climbing at 0.7 m/s after its take-off (in LOITER already),
    before flightctl had learnt the hover thrust from a steady collective (it held PX4's MPC_THR_HOVER
    0.5 against 0.34 flown), and the climb ran on for 0.42 m."""
    last = rows[-ticks:]
    return len(last) == ticks and all(float(r["z_m"]) < -4.5 and abs(float(r["vd_mps"])) < 0.2 for r in last)


def _commands_sent(tlog) -> set[int]:
    parser = codec.new_mavlink()
    data = tlog.read_bytes()
    out, i = set(), 0
    while i + 8 < len(data):
        i += 8
        length = (10 + data[i + 1] + 2 + (13 if data[i + 2] & MAV.MAVLINK_IFLAG_SIGNED else 0)) if data[i] == 0xFD \
            else 6 + data[i + 1] + 2
        for m in parser.parse_buffer(data[i:i + length]) or []:
            if m.get_type() == "COMMAND_LONG" and m.get_srcComponent() == codec.COMPANION_COMPONENT_ID:
                out.add(m.command)
        i += length
    return out


def test_the_pilot_engages_flightctl_on_px4_and_takes_it_back(px4, fly, tmp_path):
    gcs = GroundStation(px4.gcs_url, px4.system_id, quiet=True)
    try:
        flight = fly(px4, tmp_path / "rec", "--engage", "pilot", "--velocity", "3,0", "--duration", "30",
                     takeoff=None)
        gcs.wait_until(lambda g: _rows(flight, "waiting"), 60, "flightctl waiting")
        gcs.arm(30.0)
        gcs.take_off(5.0)
        gcs.wait_until(lambda g: g.mode == "AUTO.LOITER" and _hovering(_rows(flight, "waiting")), 90,
                       "the pilot's take-off and hover")
        assert gcs.set_mode("OFFBOARD"), "PX4 refused OFFBOARD: flightctl's setpoints were not streaming"
        flight.wait_mission_time(6.0, timeout_s=60)
        assert gcs.mode == "OFFBOARD"
        assert gcs.set_mode("AUTO.LOITER")
        code = flight.wait(60)
        gcs.wait_until(lambda g: g.mode == "AUTO.LOITER" and g.armed, 10, "Hold, as the pilot asked")
        assert gcs.modes_seen[-1] == "AUTO.LOITER" and gcs.armed
    finally:
        gcs.close()
    assert code == ExitCode.TAKEN_OVER, flight.stderr[-3000:]
    assert "OFFBOARD selected by the pilot: flying" in flight.stderr
    assert not _commands_sent(flight.record / "flight.tlog") & {
        MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_CMD_COMPONENT_ARM_DISARM, MAV.MAV_CMD_NAV_TAKEOFF, MAV.MAV_CMD_NAV_LAND}
    rows = flight.rows()
    first = next(i for i, r in enumerate(rows) if r["state"] == "mission")
    waiting, mission = rows[first - 1], [r for r in rows[first:] if r["state"] == "mission"]
    assert waiting["state"] == "waiting" and waiting["sent"] == "1"
    # bumpless: the first setpoints of the mission continue the one streamed while waiting (what PX4's
    # position controller held), and the take-over costs no height
    roll0, pitch0 = float(waiting["roll_sp_rad"]), float(waiting["pitch_sp_rad"])
    first_tick = mission[0]
    assert math.hypot(float(first_tick["roll_sp_rad"]) - roll0, float(first_tick["pitch_sp_rad"]) - pitch0) < 0.1
    z0 = float(mission[0]["z_m"])
    two_s = [r for r in mission if float(r["t_s"]) - float(mission[0]["t_s"]) < 2.0]
    assert max(abs(float(r["z_m"]) - z0) for r in two_s) < 0.4
    # and it flew flightctl's target
    assert max(float(r["vn_mps"]) for r in mission) > 2.5


def test_a_take_off_px4_or_the_pilot_ends_is_left_to_them(px4, fly, tmp_path):
    """During flightctl's take-off PX4 is switched to Land (what PX4's own failsafe does when its
    baro times out on a starved machine, "Failsafe: blind land"; here a ground station, since SIH
    ignores injected sensor failures): flightctl ends without flying (exit NOT_FLOWN), never asks
    PX4 for OFFBOARD or anything else, and PX4's landing stands."""
    gcs = GroundStation(px4.gcs_url, px4.system_id, quiet=True)
    try:
        flight = fly(px4, tmp_path / "rec", "--velocity", "2,0", "--duration", "10", takeoff=8.0)
        gcs.wait_until(lambda g: g.mode == "AUTO.TAKEOFF" and any(float(r["z_m"]) < -1.5 for r in _rows(flight, "takeoff")),
                       90, "flightctl's take-off above 1.5 m")
        assert gcs.set_mode("AUTO.LAND")
        code = flight.wait(60)
        gcs.wait_until(lambda g: not g.armed, 60, "PX4's landing")
    finally:
        gcs.close()
    assert code == ExitCode.NOT_FLOWN, flight.stderr[-3000:]
    assert flight.px4_took_the_takeoff(), flight.stderr[-3000:]  # what the PX4 tests' retry relies on
    assert "the vehicle left the take-off for AUTO.LAND" in flight.said
    # (PX4 sends STATUSTEXT only on a link a ground station's HEARTBEAT was heard on: flightctl's log
    # has none of PX4's words here, the heartbeat's mode is what it goes by)
    assert "OFFBOARD" not in gcs.modes_seen and "AUTO.LAND" in gcs.modes_seen, gcs.modes_seen
    sent = _commands_sent(flight.record / "flight.tlog")
    assert MAV.MAV_CMD_NAV_TAKEOFF in sent and not sent & {MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_CMD_NAV_LAND}, sent
    states = [r["state"] for r in flight.rows()]
    assert states[-1] == "done" and "mission" not in states
    # what the PX4 tests' retry then does with such an attempt: keeps it beside the record, to fly again
    fly_again(flight, px4, 1, f"modes {gcs.modes_seen}")
    assert flight.record == tmp_path / "rec-not-flown-1" and (flight.record / "flight.csv").exists()
    assert flight.stderr_path == tmp_path / "rec-not-flown-1.stderr.txt" and not (tmp_path / "rec").exists()
