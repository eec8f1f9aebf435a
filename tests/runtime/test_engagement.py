"""flightctl on a vehicle with a pilot, against the SITL over real UDP: the pilot engages, flightctl
never surprises. The SITL logs every setpoint it receives (``--setpoint-log``) and a ground
station on its GCS link watches the mode, so what the vehicle was told is checked, not assumed."""

from __future__ import annotations

import json
import math
import signal

import pytest

from flightctl.exits import ExitCode
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.runs import watch_after

from .conftest import gcs_for, read_record
from .stream_probe import assert_same_streams, stream_rates
from .test_companion import _tlog_frames

pytestmark = pytest.mark.sitl
FLIGHTCTL = codec.COMPANION_COMPONENT_ID
MODE_OR_ARMING = {MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_CMD_COMPONENT_ARM_DISARM, MAV.MAV_CMD_NAV_TAKEOFF,
                  MAV.MAV_CMD_NAV_LAND}


def _setpoints(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _commands_sent(tlog) -> set[int]:
    """The COMMAND_LONG commands flightctl itself sent (its tlog: component 191)."""
    return {m.command for _, _, m in _tlog_frames(tlog)
            if m is not None and m.get_type() == "COMMAND_LONG" and m.get_srcComponent() == FLIGHTCTL}


def test_the_pilot_engages_flightctl_flies_the_pilot_takes_it_back(sitl_factory, fly, tmp_path):
    log = tmp_path / "setpoints.jsonl"
    sitl = sitl_factory(extra_args=["--setpoint-log", str(log)])
    with gcs_for(sitl) as gcs:
        f = fly(sitl, tmp_path / "run", "--engage", "pilot", "--velocity", "3,0", "--duration", "40")
        f.wait_for_state("waiting")
        # a pilot takes off from the ground station; flightctl streams and waits, touching nothing
        gcs.arm()
        gcs.take_off(5.0)
        gcs.wait_until(lambda g: g.mode == "AUTO.LOITER" and -g.tm.position.z_m > 4.5, 60, "the pilot's take-off")
        t_airborne = gcs.tm.vehicle_time_s
        gcs.wait_until(lambda g: g.tm.vehicle_time_s > t_airborne + 3.0, 30, "3 s of waiting in the air")
        assert gcs.modes_seen == ["AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.LOITER"]
        assert gcs.set_mode("OFFBOARD")  # the pilot flips the switch
        gcs.wait_until(lambda g: g.tm.position is not None and g.tm.position.vn_mps > 2.7, 60,
                       "the vehicle following flightctl's 3 m/s north")
        assert gcs.set_mode("AUTO.LOITER")  # and takes it back
        code = f.wait(60)
        after = watch_after(gcs, 10.0)
    assert code == ExitCode.TAKEN_OVER, f.stderr[-3000:]
    assert f.summary["exit_reason"] == "mode taken away (AUTO.LOITER): stopped commanding"
    assert after["mode"] == "AUTO.LOITER" and after["armed"] and after["safe"], after  # it stays in Hold
    assert "OFFBOARD selected by the pilot: flying" in f.stderr
    # flightctl never changed the mode nor armed: those commands are the ground station's only
    assert not _commands_sent(tmp_path / "run" / "flight.tlog") & MODE_OR_ARMING
    rows = read_record(tmp_path / "run" / "flight.csv")
    states = [r["state"] for r in rows]
    assert states[0] in ("connecting", "waiting") and "mission" in states and states[-1] == "done"
    waiting = [r for r in rows if r["state"] == "waiting"]
    # disarmed on the ground: the idle setpoint; airborne in Hold: the attitude the autopilot holds
    assert any(r["sent"] == 1.0 and r["thrust_norm"] == 0.0 for r in waiting)
    airborne = [r for r in waiting if r["airborne"] == 1.0 and r["z_m"] < -4.5 and abs(r["vd_mps"]) < 0.3
                and r["sent"] == 1.0]  # (in the pilot's hover after the take-off)
    assert airborne and all(0.2 < r["thrust_norm"] < 0.8 and math.hypot(r["roll_sp_rad"], r["pitch_sp_rad"]) < 0.1
                            for r in airborne)
    # the vehicle received flightctl's mission setpoints only in the OFFBOARD the pilot selected
    ours = [s for s in _setpoints(log) if s["src"][1] == FLIGHTCTL]
    in_offboard = [s for s in ours if s["mode"] == "OFFBOARD"]
    assert in_offboard
    # silent from the tick it saw Hold: at most one heartbeat period (1 s) after the pilot's switch
    assert ours[-1]["t_s"] - in_offboard[-1]["t_s"] <= 1.05


def test_auto_on_a_disarmed_vehicle_flies_nothing_and_touches_neither_mode_nor_arming(sitl_factory, fly, tmp_path):
    sitl = sitl_factory()
    with gcs_for(sitl) as gcs:
        f = fly(sitl, tmp_path / "run", "--velocity", "2,0", "--duration", "5")
        code = f.wait(60)
        assert gcs.modes_seen == ["AUTO.LOITER"] and not gcs.armed
    assert code == ExitCode.NOT_FLOWN, f.stderr[-2000:]
    reason = f.summary["exit_reason"]
    assert "the vehicle is disarmed" in reason and "--takeoff" in reason and "\n" not in reason
    assert not _commands_sent(tmp_path / "run" / "flight.tlog") & MODE_OR_ARMING
    assert read_record(tmp_path / "run" / "flight.csv")[-1]["state"] == "done"


def test_a_take_off_taken_over_by_the_autopilot_or_the_pilot_is_left_to_them(sitl_factory, fly, tmp_path):
    """During flightctl's take-off the vehicle is switched to Land (on PX4: a failsafe, e.g. "blind
    land" when its sensors time out; here a ground station): flightctl ends at the heartbeat that
    shows it, never asks for OFFBOARD and commands nothing more; the ground station's landing stands."""
    log = tmp_path / "setpoints.jsonl"
    sitl = sitl_factory(speed="1", extra_args=["--setpoint-log", str(log)])  # real time: the GCS acts mid-climb
    with gcs_for(sitl) as gcs:
        f = fly(sitl, tmp_path / "run", "--takeoff", "8", "--velocity", "2,0", "--duration", "10")
        gcs.wait_until(lambda g: g.mode == "AUTO.TAKEOFF" and -g.tm.position.z_m > 1.0, 60, "flightctl's take-off")
        assert gcs.set_mode("AUTO.LAND")
        t_land_s = gcs.tm.vehicle_time_s
        code = f.wait(60)
        assert -gcs.tm.position.z_m > 0.5, "flightctl ended only after the landing"
        gcs.wait_until(lambda g: not g.armed, 60, "the ground station's landing")
    assert code == ExitCode.NOT_FLOWN, f.stderr[-3000:]
    reason = f.summary["exit_reason"]
    assert "the vehicle left the take-off for AUTO.LAND" in reason and "not taking OFFBOARD" in reason, reason
    assert gcs.modes_seen[:3] == ["AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.LAND"] and "OFFBOARD" not in gcs.modes_seen
    # the autopilot's own word for it, in flightctl's log as a ground station shows it
    assert "vehicle: Mode: AUTO.LAND" in f.stderr
    rows = read_record(tmp_path / "run" / "flight.csv")
    assert rows[-1]["state"] == "done" and "mission" not in {r["state"] for r in rows}
    # it gave up at the first heartbeats that show Land (1 Hz), not at the take-off's 60 s time-out
    assert rows[-1]["t_s"] - t_land_s < 2.5, (rows[-1]["t_s"], t_land_s)
    # it armed and launched the vehicle, and did nothing after: no mode, no land
    sent = _commands_sent(tmp_path / "run" / "flight.tlog")
    assert MAV.MAV_CMD_NAV_TAKEOFF in sent and not sent & {MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_CMD_NAV_LAND}
    assert not [s for s in _setpoints(log) if s["src"][1] == FLIGHTCTL and s["mode"] == "OFFBOARD"]


def test_after_a_tilt_saturation_every_setpoint_until_hold_is_level(sitl_factory, fly, tmp_path):
    log = tmp_path / "setpoints.jsonl"
    sitl = sitl_factory(extra_args=["--setpoint-log", str(log)])
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "15,0", "--duration", "7", "--max-tilt", "0.15")
    assert f.wait(120) == ExitCode.FAILSAFE, f.stderr[-2000:]
    assert "tilt saturated for more than 3 s" in f.summary["exit_reason"]
    sitl.__exit__(None, None, None)  # the log is whole once the SITL stopped
    received = [s for s in _setpoints(log) if s["src"][1] == FLIGHTCTL and s["kind"] == "attitude"]
    rows = read_record(tmp_path / "run" / "flight.csv")
    # the SITL handles (and logs) the answer to the batch ending at t at t + one lockstep period
    t_failsafe = next(r["vehicle_time_s"] for r in rows if r["state"] == "handing-back") + 0.02
    saturated = [s for s in received if s["t_s"] < t_failsafe - 0.05 and s["mode"] == "OFFBOARD"][-1]
    assert math.hypot(saturated["roll_rad"], saturated["pitch_rad"]) == pytest.approx(0.15, abs=0.01)
    # from the failsafe on, flightctl streams level until its heartbeat shows Hold (PX4's is 1 Hz)
    after = [s for s in received if s["t_s"] >= t_failsafe - 0.01]
    assert [s for s in after if s["mode"] == "OFFBOARD"], "the level setpoint reached the vehicle in OFFBOARD"
    assert len(after) >= 10 and after[-1]["mode"] == "AUTO.LOITER"
    tilts = [math.hypot(s["roll_rad"], s["pitch_rad"]) for s in after]
    step = 4.0 * 0.02 + 1e-3  # the tilt-rate limit: wings level within it, never the saturated setpoint again
    assert tilts[0] <= 0.15 - step + 2e-3 and all(b <= max(a - step, 0.0) + 2e-3 for a, b in zip(tilts, tilts[1:]))
    assert max(tilts[2:]) < 1e-6  # level
    assert after[-1]["t_s"] - t_failsafe <= 2.1  # until the heartbeat shows Hold: one or two of its periods


def test_a_ground_station_on_udpin_sees_the_vehicle_and_cannot_steer_it(sitl_factory, fly, tmp_path):
    from flightctl.mavlink.gcs import GroundStation
    from sitl.runner import free_udp_ports

    log = tmp_path / "setpoints.jsonl"
    sitl = sitl_factory(gcs=False, extra_args=["--setpoint-log", str(log)])  # its only link goes through flightctl
    (port,) = free_udp_ports(1)
    # 120 s of mission: in lockstep 1-6 s of wall time, for the ground station to see it and try (its
    # tries are paced by its own 20 ms polls of the wall clock, so how many fit depends on the machine)
    f = fly(sitl, tmp_path / "run", "--takeoff", "5", "--velocity", "0,3", "--duration", "120", "--no-land",
            "--gcs", f"udpin://127.0.0.1:{port}")
    sent = 0
    # a QGroundControl (system 255) that connects to flightctl's port (its heartbeats find it once it listens)
    with GroundStation(f"udpout://127.0.0.1:{port}", sitl.system_id, timeout_s=30) as gcs:
        gcs.wait_until(lambda g: g.mode == "OFFBOARD" and g.tm.position is not None, 60, "the flight, as QGC sees it")
        for _ in range(60):  # it tries to steer: 45 degrees of roll, at 10 Hz of the vehicle's time
            if gcs.mode != "OFFBOARD":
                break
            gcs.send(codec.attitude_target(0, sitl.system_id, 0.8, 0.0, 0.0, 0.7))
            sent += 1
            t = gcs.tm.vehicle_time_s
            gcs.wait_until(lambda g: g.tm.vehicle_time_s >= t + 0.1 or g.mode != "OFFBOARD", 10, "time to pass")
        code = f.wait(90)
    assert code == ExitCode.OK, f.stderr[-2000:]
    assert f.summary["gcs_link"]["tx_messages"] > 500  # telemetry reached it
    # every setpoint it sent while flightctl flew was dropped (but for the last two: QGC learns of the
    # hand-back from a 1 Hz HEARTBEAT, and flightctl no longer streams then, so they go on)
    assert sent >= 10 and f.summary["gcs_bridge"]["dropped_setpoints"] >= sent - 2, (sent, f.summary["gcs_bridge"])
    assert f.summary["gcs_bridge"]["forwarded"] > 0
    sitl.__exit__(None, None, None)
    received = _setpoints(log)
    # none of its setpoints reached the vehicle while flightctl flew it
    assert received and not [s for s in received if s["src"][0] == 255 and s["mode"] == "OFFBOARD"]
    rows = read_record(tmp_path / "run" / "flight.csv")
    mission = [r for r in rows if r["state"] == "mission"]
    assert max(abs(r["roll_rad"]) for r in mission) < 0.4 and abs(mission[-1]["ve_mps"] - 3.0) < 0.3


def _fly_and_compare_streams(sitl, fly, tmp_path, *args, expect):
    before = stream_rates(sitl.client_port)
    f = fly(sitl, tmp_path / "run", *args)
    code = f.wait(120)
    assert code == expect, f.stderr[-2000:]
    streams = f.summary["streams"]
    assert {"GLOBAL_POSITION_INT", "ATTITUDE", "LOCAL_POSITION_NED"} <= set(streams["restored"]), streams
    assert not streams["unanswered"], streams
    assert_same_streams(before, stream_rates(sitl.client_port))
    return f


def test_after_a_clean_flight_the_link_streams_what_it_did_before(sitl_factory, fly, tmp_path):
    sitl = sitl_factory(gcs=False, speed=5.0)  # free-running at 5x when nobody steps it: a probe keeps up
    _fly_and_compare_streams(sitl, fly, tmp_path, "--takeoff", "3", "--velocity", "2,0", "--duration", "2",
                             "--no-land", expect=ExitCode.OK)


def test_after_a_failsafe_the_link_streams_what_it_did_before(sitl_factory, fly, tmp_path):
    sitl = sitl_factory(gcs=False, speed=5.0)
    f = _fly_and_compare_streams(sitl, fly, tmp_path, "--takeoff", "3", "--velocity", "15,0", "--duration", "7",
                                 "--max-tilt", "0.15", expect=ExitCode.FAILSAFE)
    assert "tilt saturated" in f.summary["exit_reason"]


def test_after_a_crash_the_link_streams_what_it_did_before(sitl_factory, tmp_path, monkeypatch):
    """In process: the control law raises in flight (exit 5); the streams are put back all the same."""
    from flightctl.gains import load_gains
    from flightctl.mission import constant_velocity
    from flightctl.runs import fly
    from flightctl.runtime.flight_control import FlightControl
    from flightctl.runtime.options import FlyOptions

    from .conftest import SITL_GAINS

    sitl = sitl_factory(gcs=False, speed=5.0)
    before = stream_rates(sitl.client_port)
    calls = {"n": 0}
    real_tick = FlightControl.tick

    def failing_tick(self, inp):
        calls["n"] += 1
        if calls["n"] == 50:
            raise ZeroDivisionError("injected fault")
        return real_tick(self, inp)

    monkeypatch.setattr(FlightControl, "tick", failing_tick)
    opts = FlyOptions(url=sitl.pymavlink_url, clock="lockstep", takeoff_alt_m=3.0, record_dir=tmp_path / "run",
                      land_at_end=False)
    summary = fly(opts, load_gains(SITL_GAINS), constant_velocity(2.0, 0.0, 20.0))
    assert summary["exit_code"] == ExitCode.INTERNAL_ERROR, summary["exit_reason"]
    assert "GLOBAL_POSITION_INT" in summary["streams"]["restored"]
    assert_same_streams(before, stream_rates(sitl.client_port))


def test_sigterm_while_the_pilot_has_not_engaged_exits_without_touching_the_vehicle(sitl_factory, fly, tmp_path):
    sitl = sitl_factory()
    with gcs_for(sitl) as gcs:
        f = fly(sitl, tmp_path / "run", "--engage", "pilot")
        f.wait_for_state("waiting")
        f.proc.send_signal(signal.SIGTERM)
        assert f.wait(60) == ExitCode.OK, f.stderr[-2000:]
        assert gcs.modes_seen == ["AUTO.LOITER"] and not gcs.armed
    assert not _commands_sent(tmp_path / "run" / "flight.tlog") & MODE_OR_ARMING
