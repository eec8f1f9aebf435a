"""Each failsafe rule in-process: the monitor alone on a stepped clock, then the control loop and the
supervisor around it with a fake link (what is sent is recorded), no SITL and no sockets."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace

import pytest

from flightctl.exits import ExitCode, ExitStatus
from flightctl.leash import Leash
from flightctl.mavlink import codec
from flightctl.mavlink.offboard import Offboard
from flightctl.mavlink.telemetry import Telemetry
from flightctl.mission import constant_velocity
from flightctl.runtime import failsafes
from flightctl.runtime.control_loop import ControlLoop
from flightctl.runtime.flight_control import FlightControl
from flightctl.runtime.options import FlyOptions
from flightctl.runtime.pacing import Tick
from flightctl.runtime.record import FlightRecord
from flightctl.runtime.pacing import PacerStats
from flightctl.runtime.supervisor import SetpointCount, State, Supervisor
from flightctl.runtime.targets import MissionTargets

FRESH = failsafes.Observation(attitude_age_wall_s=0.01, attitude_age_vehicle_s=0.02, mode="OFFBOARD",
                              rtk_age_s=0.02, velocity_age_s=0.02)


def _run(monitor, observations, dt=0.02):
    """Step the monitor through ``observations``; the (time, exit) of the first exit, else None."""
    for k, obs in enumerate(observations):
        ended = monitor.update(k * dt, obs)
        if ended is not None:
            return k * dt, ended
    return None


# -- one rule at a time ---------------------------------------------------------------------------
def test_stale_attitude_by_arrival_and_by_the_vehicles_clock():
    wall_only = failsafes.StaleTelemetry(stale_s=0.3, stale_wall_s=0.3, vehicle_clock=False)
    assert wall_only.update(0.0, FRESH) is None
    assert wall_only.update(0.0, replace(FRESH, attitude_age_wall_s=0.29)) is None
    ended = wall_only.update(0.0, replace(FRESH, attitude_age_wall_s=0.31))
    assert ended.status is ExitStatus.STALE_TELEMETRY and ended.code is ExitCode.FAILSAFE
    # the vehicle's clock: attitude 0.31 s old by its own timestamps, though it arrived just now
    assert wall_only.update(0.0, replace(FRESH, attitude_age_vehicle_s=0.31)) is None
    vehicle = failsafes.StaleTelemetry(stale_s=0.3, stale_wall_s=1.5, vehicle_clock=True)
    assert vehicle.update(0.0, replace(FRESH, attitude_age_vehicle_s=0.31)).status is ExitStatus.STALE_TELEMETRY
    assert vehicle.update(0.0, replace(FRESH, attitude_age_wall_s=1.0)) is None  # a starved CPU is not a lost link
    # a lost position is not this rule's: the attitude stream still flows under a bridge
    assert wall_only.update(0.0, replace(FRESH, rtk_age_s=3.0, velocity_age_s=3.0)) is None


def test_position_lost_only_past_its_limits():
    m = failsafes.PositionLost(rtk_limit_s=5.0, velocity_limit_s=1.0)
    assert m.update(0.0, replace(FRESH, rtk_age_s=4.9, velocity_age_s=0.02)) is None  # bridged on GPS
    ended = m.update(0.0, replace(FRESH, rtk_age_s=5.1, velocity_age_s=0.02))
    assert ended.status is ExitStatus.POSITION_LOST and "RTK position lost for more than 5 s" in ended.reason
    ended = m.update(0.0, replace(FRESH, rtk_age_s=1.2, velocity_age_s=1.1))  # no GPS either
    assert ended.status is ExitStatus.POSITION_LOST and "no velocity" in ended.reason
    assert ended.status.action == "level" and ended.code is ExitCode.FAILSAFE


def test_mode_taken_away_ends_at_once_and_names_the_mode():
    m = failsafes.ModeTaken()
    assert m.update(0.0, FRESH) is None
    ended = m.update(0.0, replace(FRESH, mode="AUTO.LOITER"))
    assert ended.status is ExitStatus.TAKEN_OVER and ended.reason == "mode taken away (AUTO.LOITER): stopped commanding"
    assert ended.status.action == "release"


def test_tilt_saturated_only_when_held_longer_than_the_limit():
    m = failsafes.TiltSaturated(3.0)
    sat = replace(FRESH, tilt_limited=True)
    t, ended = _run(m, [sat] * 200)
    assert t == pytest.approx(3.02) and ended.status is ExitStatus.TILT_SATURATED
    assert ended.reason == "tilt saturated for more than 3 s: handed back to the autopilot's hold"
    # an unsaturated tick restarts the timer
    m = failsafes.TiltSaturated(3.0)
    pattern = ([sat] * 100 + [FRESH]) * 3
    assert _run(m, pattern) is None


def test_estimate_diverging_from_the_measurement():
    m = failsafes.EstimateDiverging(threshold_mps=3.0, limit_s=1.0)
    close = replace(FRESH, v_fwd_mps=5.0, v_est_fwd_mps=4.0)
    apart = replace(FRESH, v_right_mps=0.0, v_est_right_mps=3.5)
    assert _run(m, [close] * 200) is None
    t, ended = _run(m, [apart] * 200)
    assert t == pytest.approx(1.02) and ended.status is ExitStatus.DIVERGING and ended.code is ExitCode.FAILSAFE


def test_vehicle_saturated_by_attitude_error_or_full_collective():
    m = failsafes.VehicleSaturated(attitude_error_rad=0.3, attitude_s=1.0, thrust_s=1.5)
    assert _run(m, [replace(FRESH, attitude_error_rad=0.25)] * 200) is None  # lag in a manoeuvre is not a fault
    t, ended = _run(m, [replace(FRESH, attitude_error_rad=0.5)] * 200)
    assert t == pytest.approx(1.02) and ended.status is ExitStatus.VEHICLE_SATURATED and "0.3 rad off" in ended.reason
    m = failsafes.VehicleSaturated(attitude_error_rad=0.3, attitude_s=1.0, thrust_s=1.5)
    t, ended = _run(m, [replace(FRESH, thrust_saturated=True)] * 200)
    assert t == pytest.approx(1.52) and "collective thrust at its maximum" in ended.reason
    assert ended.status.action == "hold" and ended.code is ExitCode.FAILSAFE


def test_every_monitor_sees_every_tick():
    """check() returns the first exit but still updates the others' timers."""
    tilt = failsafes.TiltSaturated(0.05)
    obs = replace(FRESH, mode="POSCTL", tilt_limited=True)
    for k in range(5):
        ended = failsafes.check([failsafes.ModeTaken(), tilt], k * 0.02, obs)
        assert ended.status is ExitStatus.TAKEN_OVER
    assert tilt.since_s == 0.0


# -- the loop and the supervisor around them, with a fake link and a stepped clock ---------------
class SteppedClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Flight:
    """A supervisor in MISSION, its control loop, a vehicle that is only a Telemetry filled by hand."""

    def __init__(self, paper_design, tmp_path, state: State = State.MISSION, **opts):
        self.clock = SteppedClock()
        self.opt = FlyOptions(url="udpin://127.0.0.1:14540", record_dir=tmp_path, **opts)
        self.tm = Telemetry(system_id=1, component_id=1)
        self.sent: list = []
        self.targets = MissionTargets(constant_velocity(2.0, 0.0, 60.0))
        self.offboard = Offboard(self.sent.append, self.tm, lambda: 1, self.clock)
        self.count = SetpointCount()
        self.sup = Supervisor(self.opt, self.tm, self.offboard, self.targets, None, Leash.from_gains(paper_design.gains),
                              self.count, self.clock, self.clock, lambda text: None)
        self.record = FlightRecord(tmp_path / "flight.csv")
        self.fc = FlightControl(paper_design, limits=self.opt.limits)
        self.loop = ControlLoop(self.opt, self.tm, self.sup, self.targets, self.fc, self._send, self.offboard.mode,
                                lambda: 1, self.record, self.clock, self.clock, PacerStats(), self.count)
        self.mode = "OFFBOARD" if state is State.MISSION else "POSCTL"
        self.armed, self.landed_state = True, codec.MAV.MAV_LANDED_STATE_IN_AIR
        self.hear()
        if state is State.MISSION:
            for s in (State.PRIMING, State.ENTER_OFFBOARD, State.MISSION):
                self.sup._enter(s)
            self.sup.engaged = True
            self.sup._take_control((0.0, 0.0))
        else:
            self.sup._enter(state)

    def _send(self, msg) -> bool:
        self.sent.append(msg)
        return True

    def hear(self, attitude=True, position=True) -> None:
        """The vehicle speaks now (its clock in step with ours)."""
        t, tm = self.clock(), self.tm
        tm.vehicle_time_s = t
        tm.heartbeat = codec.Heartbeat(1, 12, 13, self.armed, self.mode)
        tm.heartbeat_wall_s = t
        tm.landed_state = self.landed_state
        if attitude:
            tm.attitude, tm.attitude_wall_s = codec.Attitude(t, 0.0, 0.0, 0.0), t
        if position:
            tm.position, tm.position_wall_s = codec.LocalPosition(t, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0), t

    def step(self, **hear) -> None:
        self.clock.t += 0.02
        if hear:
            self.hear(**hear)
        n = len(self.sent)
        self.loop.tick(Tick(self.clock(), self.clock(), self.clock()))
        # the setpoints (and commands) the tick sent; the link's TIMESYNC requests (its round trip) aside
        return [m for m in self.sent[n:] if m.get_type() != "TIMESYNC"]


def test_lost_position_without_gps_levels_then_the_supervisor_hands_back(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path)
    for _ in range(10):
        (msg,) = f.step(attitude=True, position=True)
        assert msg.get_type() == "SET_ATTITUDE_TARGET"
    # the position stream stops; attitude still arrives; no GPS to bridge on
    for k in range(100):
        before = f.loop.last_output
        out = f.step(attitude=True, position=False)
        if f.sup.state is State.FAILSAFE_LEVEL:
            break
    assert f.sup.state is State.FAILSAFE_LEVEL and 0.98 <= k * 0.02 <= 1.1  # the 1 s velocity-loss limit
    assert f.sup.exit.status is ExitStatus.POSITION_LOST and f.sup.stale_events == 1
    assert f.loop.velocity.source == "none"
    (msg,) = out
    roll, pitch = codec.euler_from_quaternion(msg.q)[:2]
    # wings level, reached within the tilt-rate limit (4 rad/s: 0.08 rad a tick), like any command
    assert math.hypot(roll - before.roll_sp_rad, pitch - before.pitch_sp_rad) <= 0.08 + 1e-6
    for _ in range(5):
        (msg,) = f.step(attitude=True, position=False)
    assert codec.euler_from_quaternion(msg.q)[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    f.clock.t += f.opt.failsafe_level_s  # the supervisor's level phase ends on the wall clock
    (msg,) = f.step(attitude=True, position=True)
    assert f.sup.state is State.HANDING_BACK
    # the hand-back holds: level until the heartbeat shows the vehicle out of OFFBOARD ...
    assert codec.euler_from_quaternion(msg.q)[:2] == pytest.approx((0.0, 0.0), abs=1e-6)
    assert all(len(f.step(attitude=True, position=True)) == 1 for _ in range(20))
    f.mode = "AUTO.LOITER"
    assert f.step(attitude=True, position=True) == []  # ... then nothing
    assert all(f.step(attitude=True, position=True) == [] for _ in range(5))


def test_an_rtk_dropout_is_bridged_on_gps_until_the_rtk_limit(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path)
    for _ in range(10):
        f.step(attitude=True, position=True)
    sources = []
    for k in range(400):  # 8 s without RTK; GPS_RAW_INT keeps coming
        f.tm.gps = codec.GpsVelocity(f.clock.t, 0.0, 0.0, 3)
        f.tm.gps_wall_s = f.clock.t
        f.step(attitude=True, position=False)
        sources.append(f.loop.velocity.source)
        if f.sup.state is not State.MISSION:
            break
    assert sources[:15] == ["rtk"] * 15 and sources[20] == "gps"  # 0.3 s of prediction on RTK's last, then GPS
    assert f.sup.exit.status is ExitStatus.POSITION_LOST and "RTK position lost for more than 5 s" in f.sup.exit.reason
    assert 5.0 <= k * 0.02 <= 5.1


def test_mode_change_by_a_pilot_stops_the_very_next_setpoint(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path)
    assert len(f.step(attitude=True)) == 1
    f.mode = "POSCTL"
    assert f.step(attitude=True) == [] and f.sup.state is State.HANDING_BACK
    assert f.sup.exit.code is ExitCode.TAKEN_OVER and f.sup.exit.status.action == "release"
    assert all(f.step(attitude=True) == [] for _ in range(20))


def test_unreachable_target_saturates_the_tilt_and_hands_back(paper_design, tmp_path):
    from flightctl.runtime.flight_control import Limits

    f = Flight(paper_design, tmp_path, limits=Limits(max_tilt_rad=0.05))
    f.targets = f.loop.targets = f.sup.targets = MissionTargets(constant_velocity(15.0, 0.0, 60.0))
    f.targets.start(f.clock(), (0.0, 0.0))
    n = 0
    while f.sup.state is State.MISSION and n < 1000:
        f.step(attitude=True, position=True)
        n += 1
    assert f.sup.exit.status is ExitStatus.TILT_SATURATED and 3.0 < n * 0.02 < 3.5


def test_allowed_edges_only(paper_design, tmp_path):
    f = Flight(paper_design, tmp_path)
    with pytest.raises(RuntimeError, match="mission -> arming is not allowed"):
        f.sup._enter(State.ARMING)


def test_a_heartbeat_built_before_the_switch_does_not_undo_it():
    """PX4's 1 Hz heartbeat can be built just before it switches to OFFBOARD and arrive after the
    ACK: that one does not count as the pilot taking the vehicle back; the next one would."""
    clock = SteppedClock()
    tm = Telemetry(system_id=1, component_id=1)
    tm.heartbeat, tm.heartbeat_wall_s, tm.heartbeats = codec.Heartbeat(1, 12, 13, True, "AUTO.LOITER"), clock.t, 5
    off = Offboard(lambda msg: None, tm, lambda: 1, clock)

    def heartbeat(mode):
        clock.t += 0.5
        tm.heartbeat, tm.heartbeat_wall_s = codec.Heartbeat(1, 12, 13, True, mode), clock.t
        tm.heartbeats += 1

    off._mode_accepted = ("OFFBOARD", clock.t, "AUTO.LOITER", tm.heartbeats)  # what set_mode(trust_ack) records
    assert off.mode() == "OFFBOARD"
    heartbeat("AUTO.LOITER")  # built before the switch
    assert off.mode() == "OFFBOARD"
    heartbeat("AUTO.LOITER")  # a pilot switched back: now it counts
    assert off.mode() == "AUTO.LOITER"
    heartbeat("OFFBOARD")
    assert off.mode() == "OFFBOARD"
    off._mode_accepted = ("OFFBOARD", clock.t, "OFFBOARD", tm.heartbeats)
    heartbeat("POSCTL")  # a different mode is never stale
    assert off.mode() == "POSCTL"
