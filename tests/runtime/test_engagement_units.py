"""Engagement, the leash, the hand-back and the ground-station filter, in-process: pure rules on
plain values, then the supervisor and control loop around them with a fake link and a stepped
clock (tests/runtime/test_failsafes_units.py's ``Flight``), no SITL and no sockets."""

from __future__ import annotations

import asyncio
import math

import pytest

from flightctl.exits import Exit, ExitStatus
from flightctl.leash import (Leash, mission_path_extremes, mission_problem, mission_reach_m, stopping_distance_m,
                             velocity_reach_m)
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.offboard import CommandRefused
from flightctl.mission import constant_velocity, mission_from_dict
from flightctl.runtime import failsafes
from flightctl.runtime.engagement import (STALE_HEARTBEAT_S, PilotEngagement, TakeoffWatch, Vehicle, auto_refusal,
                                          vehicle_readiness)
from flightctl.runtime.gcs_bridge import GcsBridge, forwards
from flightctl.runtime.streams import StreamRates
from flightctl.runtime.supervisor import State
from flightctl.runtime.targets import MissionTargets

from .test_failsafes_units import Flight

AIR = Vehicle.AIRBORNE


# -- engagement, pure ---------------------------------------------------------------------------------
def test_readiness_from_heartbeat_and_landed_state():
    assert vehicle_readiness(None, True) is Vehicle.UNKNOWN and vehicle_readiness(True, None) is Vehicle.UNKNOWN
    assert vehicle_readiness(False, True) is Vehicle.DISARMED
    assert vehicle_readiness(True, False) is Vehicle.ON_GROUND and vehicle_readiness(True, True) is AIR


def test_auto_takes_only_a_vehicle_it_launches_or_one_already_flying():
    assert auto_refusal(AIR, takeoff=False, mode="POSCTL") is None
    assert auto_refusal(Vehicle.DISARMED, takeoff=True, mode="AUTO.LOITER") is None
    for readiness in (Vehicle.DISARMED, Vehicle.ON_GROUND, Vehicle.UNKNOWN):
        reason = auto_refusal(readiness, takeoff=False, mode="AUTO.LOITER")
        assert reason is not None and "--takeoff" in reason and "\n" not in reason
    assert "disarmed" in auto_refusal(Vehicle.DISARMED, takeoff=False, mode="AUTO.LOITER")
    assert "landed state is unknown" in auto_refusal(Vehicle.UNKNOWN, takeoff=True, mode="AUTO.LOITER")
    # another offboard program flies it: never taken over, take-off or not
    assert "already in OFFBOARD" in auto_refusal(AIR, takeoff=False, mode="OFFBOARD")
    assert "already in OFFBOARD" in auto_refusal(AIR, takeoff=True, mode="OFFBOARD")


def test_the_pilot_engages_on_a_selection_of_offboard_only():
    gate = PilotEngagement()
    d = gate.update("POSCTL", AIR)
    assert (d.engage, d.stream, d.idle) == (False, True, False) and "waiting for the pilot" in d.note
    assert gate.update("POSCTL", AIR).note is None  # said once
    d = gate.update("OFFBOARD", AIR)
    assert d.engage and d.stream and "selected by the pilot" in d.note


def test_offboard_before_flightctl_started_is_not_a_selection():
    gate = PilotEngagement()
    d = gate.update("OFFBOARD", AIR)
    assert not d.engage and not d.stream and "before flightctl started" in d.note  # another program's: silent
    assert not gate.update("OFFBOARD", AIR).engage
    assert not gate.update("AUTO.LOITER", AIR).engage
    assert gate.update("OFFBOARD", AIR).engage  # a new selection
    gate.rearm()  # taken over: only a new selection engages again
    assert not gate.update("OFFBOARD", AIR).engage
    assert gate.update("POSCTL", AIR).engage is False and gate.update("OFFBOARD", AIR).engage


@pytest.mark.parametrize("readiness", [Vehicle.DISARMED, Vehicle.ON_GROUND])
def test_offboard_on_the_ground_idles(readiness):
    gate = PilotEngagement()
    d = gate.update("POSCTL", readiness)
    assert (d.engage, d.stream, d.idle) == (False, True, True) and "idle setpoint" in d.note
    d = gate.update("OFFBOARD", readiness)
    assert (d.engage, d.stream, d.idle) == (False, True, True) and "idle until it is armed and airborne" in d.note


# -- the take-off, pure ----------------------------------------------------------------------------
def test_a_take_off_is_flightctls_while_the_vehicle_climbs_or_holds_armed():
    w = TakeoffWatch("AUTO.LOITER", accepted_s=10.0)
    assert w.reason("AUTO.LOITER", True, 10.1) is None  # the heartbeat of before the ACK
    assert w.reason("AUTO.TAKEOFF", True, 11.0) is None
    assert w.reason("AUTO.LOITER", True, 30.0) is None  # the take-off's end
    for mode in ("AUTO.LAND", "AUTO.RTL", "POSCTL", "OFFBOARD"):  # a failsafe, the pilot, another program
        assert w.reason(mode, True, 12.0) == (f"the vehicle left the take-off for {mode} "
                                              "(a failsafe, the pilot or a ground station)")
    assert w.reason("AUTO.TAKEOFF", False, 12.0) == "the vehicle disarmed during the take-off"


def test_the_mode_of_before_the_take_off_is_no_change_only_while_a_heartbeat_may_be_stale():
    w = TakeoffWatch("POSCTL", accepted_s=10.0)
    assert w.reason("POSCTL", True, 10.0 + STALE_HEARTBEAT_S - 0.01) is None
    assert "left the take-off for POSCTL" in w.reason("POSCTL", True, 10.0 + STALE_HEARTBEAT_S)
    w = TakeoffWatch("POSCTL", accepted_s=10.0)
    assert w.reason("AUTO.TAKEOFF", True, 10.5) is None
    assert "left the take-off for POSCTL" in w.reason("POSCTL", True, 10.6)  # after TAKEOFF: the pilot's switch


# -- the leash, pure -------------------------------------------------------------------------------
def test_mission_reach_integrates_the_targets_and_adds_the_stop():
    leg = mission_from_dict({"name": "leg", "segment": [
        {"kind": "velocity", "duration_s": 10, "velocity_ned_mps": [3.0, 4.0]},  # 50 m out
        {"kind": "velocity", "duration_s": 10, "velocity_ned_mps": [-3.0, -4.0]},  # and back
        {"kind": "hold", "duration_s": 5}]})
    stop = stopping_distance_m(5.0, 0.5)
    assert stop == pytest.approx(25.0 / (2 * 9.80665 * math.tan(0.5)))
    assert mission_reach_m(leg, 0.5) == pytest.approx(50.0 + stop)
    assert mission_reach_m(leg, 0.5, start_ne_m=(0.0, 30.0)) == pytest.approx(math.hypot(30.0, 70.0) + stop)
    # a sine moves A P / pi one way at its half period: 3 * 10 / pi = 9.55 m, and back to 0 at the period
    sine = mission_from_dict({"name": "s", "segment": [
        {"kind": "sine", "duration_s": 20, "axis": "east", "amplitude_mps": 3.0, "period_s": 10.0}]})
    far = max(math.hypot(*p) for p in mission_path_extremes(sine))
    assert far == pytest.approx(30.0 / math.pi)
    assert mission_path_extremes(sine)[-1] == pytest.approx((0.0, 0.0), abs=1e-9)
    # a position segment goes to its point (relative to the start) and stays there
    point = mission_from_dict({"name": "p", "segment": [
        {"kind": "position", "duration_s": 60, "position_ned_m": [80.0, 0.0], "max_speed_mps": 3.0}]})
    assert max(math.hypot(*p) for p in mission_path_extremes(point)) == pytest.approx(80.0)
    assert mission_path_extremes(point)[-1][0] == pytest.approx(80.0, abs=0.01)


def test_a_mission_beyond_the_leash_is_refused_in_one_line():
    leash = Leash(100.0, (1.0, 120.0))
    assert mission_problem(constant_velocity(5.0, 0.0, 15.0), leash, 0.5) is None  # 75 m + 5 m to stop
    problem = mission_problem(constant_velocity(5.0, 0.0, 20.0), leash, 0.5)
    assert "beyond the envelope's max_distance_m 100" in problem and "\n" not in problem
    assert velocity_reach_m((90.0, 0.0), -5.0, 0.0, 10.0, 0.5) < 100.0  # back towards the engage point
    assert velocity_reach_m((90.0, 0.0), 5.0, 0.0, 2.0, 0.5) > 100.0


def test_the_altitude_band():
    leash = Leash(100.0, (2.0, 50.0))
    assert leash.altitude_problem(5.0) is None
    assert "below the envelope's altitude_band_m [2, 50]" in leash.altitude_problem(1.5)
    assert "above" in leash.altitude_problem(51.0)


def test_the_leash_monitor_hands_back_when_carried_out():
    monitor = failsafes.LeashBroken(Leash(100.0, (2.0, 50.0)))
    fresh = failsafes.Observation(0.01, 0.02, "OFFBOARD", altitude_m=10.0)
    assert monitor.update(0.0, fresh) is None
    from dataclasses import replace

    out = monitor.update(0.0, replace(fresh, distance_from_engage_m=100.5))
    assert out.status is ExitStatus.LEASH and "100.5 m from where flightctl took control" in out.reason
    assert out.status.action == "hold" and "handed back" in out.reason
    assert monitor.update(0.0, replace(fresh, altitude_m=1.0)).status is ExitStatus.LEASH
    assert monitor.update(0.0, replace(fresh, altitude_m=None)) is None  # unknown (RTK out): no verdict


# -- the ground station: it may change the mode, not steer ---------------------------------------------
def test_the_ground_station_filter():
    for kind in ("HEARTBEAT", "COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "PARAM_REQUEST_LIST", "MISSION_COUNT",
                 "MISSION_ITEM_INT", "LOG_REQUEST_LIST", "FILE_TRANSFER_PROTOCOL", "MANUAL_CONTROL", "SET_MODE",
                 "GPS_RTCM_DATA"):
        assert forwards(kind, flightctl_commands=True), kind
    for kind in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"):
        assert not forwards(kind, flightctl_commands=True) and forwards(kind, flightctl_commands=False)
    assert not forwards("HIL_STATE_QUATERNION", False) and not forwards("ATTITUDE", False)


def test_the_bridge_counts_what_it_drops():
    gcs = codec.new_mavlink(255, MAV.MAV_COMP_ID_MISSIONPLANNER)
    to_vehicle, commanding = [], [True]
    bridge = GcsBridge(to_vehicle.append, lambda: commanding[0])

    def frame(msg):
        return gcs.parse_char(msg.pack(gcs))

    bridge.from_gcs(frame(codec.gcs_heartbeat()), 0.0)
    bridge.from_gcs(frame(codec.attitude_target(0, 1, 0.5, 0.0, 0.0, 0.5)), 0.0)
    bridge.from_gcs(frame(codec.set_mode_command(1, "AUTO.LOITER")), 0.0)
    commanding[0] = False
    bridge.from_gcs(frame(codec.attitude_target(0, 1, 0.5, 0.0, 0.0, 0.5)), 0.0)
    assert len(to_vehicle) == 3 and bridge.stats["dropped_setpoints"] == 1
    assert bridge.stats["dropped"] == {"SET_ATTITUDE_TARGET": 1} and bridge.stats["forwarded"] == 3


# -- streams: put back what flightctl changed -----------------------------------------------------------
class _Vehicle:
    """An Offboard stand-in that answers SET_MESSAGE_INTERVAL: accepted, refused or silent by message id."""

    def __init__(self, answers):
        self.answers, self.sent, self.clock = answers, [], lambda: 0.0

    def target(self):
        return 1

    def send(self, msg):
        self.sent.append(msg)

    async def command(self, command, *params, timeout_s=1.0, retries=3):
        self.sent.append((command, *params))
        return self.answers.get(int(params[0]))


def test_every_changed_rate_is_put_back_to_its_default():
    att, vfr, alt = MAV.MAVLINK_MSG_ID_ATTITUDE, MAV.MAVLINK_MSG_ID_VFR_HUD, MAV.MAVLINK_MSG_ID_ALTITUDE
    vehicle = _Vehicle({att: MAV.MAV_RESULT_ACCEPTED, vfr: MAV.MAV_RESULT_UNSUPPORTED})
    rates = StreamRates(vehicle)
    rates.ask(att, 50.0)
    rates.ask(vfr, 0.0)
    rates.ask(alt, 0.0)
    rates.ask(att, 50.0)  # asked twice, restored once
    asked = [m for m in vehicle.sent if not isinstance(m, tuple)]
    assert [m.param1 for m in asked] == [att, vfr, alt, att] and asked[1].param2 == -1  # -1: stop the stream
    asyncio.run(rates.restore())
    restores = [m for m in vehicle.sent if isinstance(m, tuple)]
    assert restores == [(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, att, 0), (MAV.MAV_CMD_SET_MESSAGE_INTERVAL, vfr, 0),
                        (MAV.MAV_CMD_SET_MESSAGE_INTERVAL, alt, 0)]  # interval 0: the autopilot's default
    assert rates.summary() == {"changed": ["ATTITUDE", "VFR_HUD", "ALTITUDE"], "restored": ["ATTITUDE"],
                               "refused": ["VFR_HUD"], "unanswered": ["ALTITUDE"]}


# -- the supervisor and the loop: the pilot's engagement, the hand-back --------------------------------
def _attitude(msg) -> tuple[float, float]:
    return codec.euler_from_quaternion(msg.q)[:2]


def test_waiting_streams_what_the_autopilot_holds_and_engages_on_the_pilots_selection(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path, state=State.WAITING)
    (msg,) = f.step(attitude=True)
    assert f.sup.state is State.WAITING and _attitude(msg) == pytest.approx((0.0, 0.0), abs=1e-9)
    # the autopilot's own setpoint (ATTITUDE_TARGET) is what the vehicle holds: stream that
    f.tm.autopilot_target = codec.AutopilotTarget(f.clock.t, 0.62, 0.05, -0.03, 0.0)
    f.tm.autopilot_target_wall_s = f.clock.t
    (msg,) = f.step(attitude=True)
    assert _attitude(msg) == pytest.approx((0.05, -0.03), abs=1e-6)
    for _ in range(60):  # 1.2 s of a steady hold: the autopilot's collective (0.62) is learnt as the hover thrust
        f.tm.autopilot_target = codec.AutopilotTarget(f.clock.t, 0.62, 0.05, -0.03, 0.0)
        f.tm.autopilot_target_wall_s = f.clock.t
        (msg,) = f.step(attitude=True)
    assert f.fc.hover_thrust_initial == pytest.approx(0.62 * math.cos(0.05) * math.cos(0.03), abs=0.01)
    assert f.sup.engage_point_ne_m is None and not f.sup.engaged
    f.tm.position = codec.LocalPosition(f.clock.t, 12.0, -3.0, -5.0, 0.0, 0.0, 0.0)
    f.mode = "OFFBOARD"  # the pilot flips the switch
    sent = f.step(attitude=True, position=False)
    assert f.sup.state is State.MISSION and f.sup.engaged and len(sent) == 1
    assert f.sup.engage_point_ne_m == (12.0, -3.0)
    assert f.loop.last_output.target_fwd_mps == pytest.approx(2.0)  # the mission flies from this tick


def test_another_programs_offboard_is_left_alone_and_a_disarmed_vehicle_gets_the_idle_setpoint(paper_design,
                                                                                               tmp_path):
    f = Flight(paper_design, tmp_path, state=State.WAITING)
    f.mode = "OFFBOARD"  # someone else flies it in OFFBOARD: flightctl stays silent
    assert all(f.step(attitude=True) == [] for _ in range(10)) and f.sup.state is State.WAITING
    f.mode, f.armed, f.landed_state = "AUTO.LOITER", False, MAV.MAV_LANDED_STATE_ON_GROUND
    (msg,) = f.step(attitude=True)
    assert _attitude(msg) == (0.0, 0.0) and msg.thrust == 0.0  # idle
    f.mode = "OFFBOARD"  # selected on the ground: idle, not flown
    (msg,) = f.step(attitude=True)
    assert msg.thrust == 0.0 and f.sup.state is State.WAITING
    f.sup.end(Exit(ExitStatus.STOPPED_BY_SIGNAL))
    asyncio.run(f.sup.finish())
    assert f.sup.state is State.DONE
    assert not [m for m in f.sent if m.get_type() == "COMMAND_LONG"]  # never a mode change, never arming


def test_a_tilt_saturation_hands_back_level_until_the_heartbeat_leaves_offboard(paper_design, tmp_path):
    from flightctl.runtime.flight_control import Limits

    f = Flight(paper_design, tmp_path, limits=Limits(max_tilt_rad=0.3))
    f.targets = f.loop.targets = f.sup.targets = MissionTargets(constant_velocity(15.0, 0.0, 60.0))
    f.targets.start(f.clock(), (0.0, 0.0))
    while f.sup.state is State.MISSION:
        last = f.step(attitude=True, position=True)
    assert f.sup.exit.status is ExitStatus.TILT_SATURATED and f.sup.state is State.HANDING_BACK
    (msg,) = last  # the tick that saw it streams the level setpoint, never the saturated one again
    tilts = [math.hypot(*_attitude(msg))]
    for _ in range(40):
        (msg,) = f.step(attitude=True, position=True)
        tilts.append(math.hypot(*_attitude(msg)))
    step = f.opt.limits.max_tilt_rate_rad_s * 0.02
    assert tilts[0] <= 0.3 - step + 1e-6 and all(b <= max(a - step, 0.0) + 1e-6 for a, b in zip(tilts, tilts[1:]))
    assert tilts[-1] == 0.0
    f.mode = "AUTO.LOITER"
    assert f.step(attitude=True, position=True) == [] and not f.sup.hand_back_streams


def test_the_hand_back_stream_is_bounded(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path)
    f.sup.end(Exit(ExitStatus.ABORT_COMMANDED))
    assert f.sup.state is State.HANDING_BACK
    assert len(f.step(attitude=True)) == 1
    f.clock.t += f.opt.handback_stream_s  # the vehicle never leaves OFFBOARD (a one-way link, say)
    assert f.step(attitude=True) == []  # PX4's COM_OF_LOSS_T takes it from the level setpoint


def test_the_monitors_run_from_enter_offboard_on(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path, state=State.PRIMING)
    f.sup.engaged = True
    f.sup.engage_point_ne_m = (0.0, 0.0)
    f.sup._enter(State.ENTER_OFFBOARD)
    f.step(attitude=True)
    f.clock.t += 1.0  # the vehicle goes silent while flightctl waits for OFFBOARD
    f.step()
    assert f.sup.exit.status is ExitStatus.STALE_TELEMETRY and f.sup.state is State.HANDING_BACK


def test_the_leash_ends_a_mission_carried_out_of_its_band(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path)
    f.step(attitude=True, position=True)
    f.tm.position = codec.LocalPosition(f.clock.t + 0.02, 0.0, 0.0, -0.5, 0.0, 0.0, 0.0)  # 0.5 m: below the band
    f.step(attitude=True, position=False)
    assert f.sup.exit.status is ExitStatus.LEASH and "below the envelope's altitude_band_m" in f.sup.exit.reason


@pytest.mark.parametrize("engage,status,land_at_end,signal,lands", [
    ("auto", ExitStatus.MISSION_COMPLETE, True, False, True),
    ("auto", ExitStatus.MISSION_COMPLETE, False, False, False),
    ("auto", ExitStatus.STOPPED_BY_SIGNAL, False, True, True),
    ("auto", ExitStatus.TILT_SATURATED, True, False, False),
    ("pilot", ExitStatus.MISSION_COMPLETE, True, False, False),  # the pilot lands it
    ("pilot", ExitStatus.STOPPED_BY_SIGNAL, True, True, False),  # a service stopped: Hold, the pilot lands
    ("pilot", ExitStatus.LAND_COMMANDED, True, False, True),  # an operator's explicit land command
])
def test_who_lands_after_the_hand_back(paper_design, tmp_path, engage, status, land_at_end, signal, lands):
    f = Flight(paper_design, tmp_path, engage=engage, land_at_end=land_at_end)
    if signal:
        f.sup.on_signal()
    assert f.sup._lands(status.action) is lands


def test_a_vehicle_silent_while_waiting_ends_the_wait_when_asked(paper_design, tmp_path):
    """serve (silence_s): the autopilot rebooted or the radio dropped; the next session reconnects and
    asks for its streams anew. fly (silence_s None) waits on."""
    for silence_s, ends in ((3.0, True), (None, False)):
        f = Flight(paper_design, tmp_path / str(silence_s), state=State.WAITING, silence_s=silence_s)
        f.step(attitude=True)
        f.clock.t += 3.5  # nothing heard since
        f.step()
        if ends:
            assert f.sup.exit.status is ExitStatus.NOT_FLOWN and "went silent for 3 s" in f.sup.exit.reason
        else:
            assert f.sup.exit is None and f.sup.state is State.WAITING


class ScriptedClock:
    """The supervisor's flight clock for a :class:`Flight`: each pause is one 20 ms step of the
    stepped clock, after which ``script(flight)`` changes the vehicle and it speaks."""

    def __init__(self, flight, script):
        self.f, self.script = flight, script

    def now(self) -> float:
        return self.f.clock()

    async def pause(self) -> None:
        self.f.clock.t += 0.02
        self.script(self.f)
        self.f.hear()
        await asyncio.sleep(0)

    async def sleep(self, duration_s: float) -> None:
        t_end = self.now() + duration_s
        while self.now() < t_end:
            await self.pause()

    async def until(self, condition) -> None:
        while not condition():
            await self.pause()


def _hovering_in_hold(paper_design, tmp_path, script) -> Flight:
    f = Flight(paper_design, tmp_path, state=State.CONNECTING)
    f.mode = "AUTO.LOITER"
    f.hear()
    f.count.sent = 1  # the control loop streams
    f.sup.flight_clock = f.offboard.flight_clock = ScriptedClock(f, script)
    return f


def _mode_requests(f) -> list:
    return [m for m in f.sent if m.get_type() == "COMMAND_LONG" and m.command == MAV.MAV_CMD_DO_SET_MODE]


async def test_a_mode_change_before_the_take_over_leaves_the_vehicle_to_whoever_made_it(paper_design, tmp_path):
    """After the take-off, while flightctl primes the stream and waits for a calm hover, the
    autopilot lands (a failsafe) or the pilot switches: flightctl must not switch it to OFFBOARD."""
    t0 = 100.0

    def failsafe_land(f):
        if f.clock.t - t0 >= 0.5:
            f.mode = "AUTO.LAND"

    f = _hovering_in_hold(paper_design, tmp_path / "land", failsafe_land)
    with pytest.raises(CommandRefused, match="went from AUTO.LOITER to AUTO.LAND before flightctl took over"):
        await f.sup._enter_offboard()
    assert not _mode_requests(f) and not f.sup.engaged
    assert f.clock.t - t0 < 0.6  # at the first heartbeat that shows it, not after the prime and settle

    def disarmed(f):
        if f.clock.t - t0 >= 0.5:
            f.armed = False

    f = _hovering_in_hold(paper_design, tmp_path / "disarm", disarmed)
    with pytest.raises(CommandRefused, match="went from AUTO.LOITER to disarmed"):
        await f.sup._enter_offboard()
    assert not _mode_requests(f)

    # unchanged, it asks for OFFBOARD (prime 1 s, calm 1 s); the ACK is left out: it gives up after the time-out
    f = _hovering_in_hold(paper_design, tmp_path / "calm", lambda f: None)
    with pytest.raises(CommandRefused, match="did not enter OFFBOARD"):
        await f.sup._enter_offboard()
    assert _mode_requests(f) and f.sup.engaged
