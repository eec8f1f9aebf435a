"""Commander rules in-process (simulated time only)."""

from __future__ import annotations

import math

from sitl.physics import quat
from sitl.autopilot.commander import Autopilot
from sitl.autopilot.vehicle import Vehicle


def _ap(**params) -> Autopilot:
    ap = Autopilot(Vehicle.from_file(seed=4))
    for k, v in params.items():
        assert ap.set_param(k, v)
    return ap


def _hover_sp(ap, roll_rad=0.0):
    return ("attitude", quat.from_euler(roll_rad, 0.0, 0.0),
            ap.vehicle.hover_thrust_norm / math.cos(roll_rad), None)


def _takeoff(ap, alt=5.0):
    ap.run_for(1.0)
    assert ap.arm()[0]
    ap.set_param("MIS_TAKEOFF_ALT", alt)
    assert ap.takeoff(None)[0]
    ap.run_for(8.0)
    assert ap.mode == "AUTO.LOITER"
    assert abs(ap.vehicle.state.pos_ned_m[2] + alt) < 0.3


def test_arming_refused_while_settling_and_in_air():
    ap = _ap()
    ok, why = ap.arm()
    assert not ok and "settled" in why
    ap.run_for(1.0)
    assert ap.arm()[0]
    assert ap.disarm()[0]
    assert ap.arm(force=True)[0]


def test_preflight_auto_disarm():
    ap = _ap(COM_DISARM_PRFLT=3.0)
    ap.run_for(1.0)
    ap.arm()
    ap.run_for(3.2)
    assert not ap.armed


def test_offboard_needs_a_stream_and_setpoints_act_only_in_offboard():
    ap = _ap()
    _takeoff(ap)
    assert not ap.set_mode("OFFBOARD")[0]             # nothing streamed yet
    y0 = ap.vehicle.state.pos_ned_m[1]
    for _ in range(50):                               # stream a 10 deg roll while in hold
        ap.offboard_setpoint(_hover_sp(ap, math.radians(10)))
        ap.run_for(0.02)
    assert abs(ap.vehicle.state.pos_ned_m[1] - y0) < 0.1      # ignored outside OFFBOARD
    assert ap.set_mode("OFFBOARD")[0]
    for _ in range(100):
        ap.offboard_setpoint(_hover_sp(ap, math.radians(10)))
        ap.run_for(0.02)
    assert ap.vehicle.state.pos_ned_m[1] - y0 > 1.0           # rolled right: moved east


def test_offboard_loss_holds_then_lands_and_disarms():
    ap = _ap(COM_OF_LOSS_T=1.0, SIM_OBL_LAND_T=3.0)
    _takeoff(ap)
    for _ in range(20):
        ap.offboard_setpoint(_hover_sp(ap))
        ap.run_for(0.02)
    assert ap.set_mode("OFFBOARD")[0]
    for _ in range(25):
        ap.offboard_setpoint(_hover_sp(ap))
        ap.run_for(0.02)
    t_last = ap.t_s
    ap.run_for(0.9)
    assert ap.mode == "OFFBOARD"
    ap.run_for(0.2)
    assert ap.mode == "AUTO.LOITER" and ap.t_s - t_last > 1.0
    ap.run_for(3.0)
    assert ap.mode == "AUTO.LAND"
    ap.run_for(12.0)
    assert ap.vehicle.landed and not ap.armed
    texts = [t for _, t in ap.messages]
    assert any("offboard lost" in t for t in texts)


def test_offboard_loss_land_immediately_with_obl_act_4():
    ap = _ap(COM_OBL_RC_ACT=4.0)
    _takeoff(ap)
    for _ in range(20):
        ap.offboard_setpoint(_hover_sp(ap))
        ap.run_for(0.02)
    ap.set_mode("OFFBOARD")
    ap.run_for(1.2)
    assert ap.mode == "AUTO.LAND"


def test_rtl_returns_home_and_lands():
    ap = _ap(RTL_RETURN_ALT=6.0)
    _takeoff(ap)
    ap.vehicle.set_position_target((8.0, 0.0, -5.0))
    ap.hold_pos_m = (8.0, 0.0, -5.0)
    ap.run_for(8.0)
    assert ap.rtl()[0]
    ap.run_for(30.0)
    p = ap.vehicle.state.pos_ned_m
    assert math.hypot(p[0], p[1]) < 1.0 and ap.vehicle.landed


def test_hold_brakes_to_a_stop_then_holds_there():
    ap = _ap()
    _takeoff(ap)
    for _ in range(20):
        ap.offboard_setpoint(_hover_sp(ap))
        ap.run_for(0.02)
    ap.set_mode("OFFBOARD")
    for _ in range(100):                               # 2 s at 10 deg roll: ~3 m/s east
        ap.offboard_setpoint(_hover_sp(ap, math.radians(10)))
        ap.run_for(0.02)
    assert ap.vehicle.state.vel_ned_mps[1] > 2.0
    ap.set_mode("AUTO.LOITER")
    ap.run_for(6.0)
    y_stop = ap.vehicle.state.pos_ned_m[1]
    ap.run_for(10.0)
    assert not ap.braking and abs(ap.vehicle.state.pos_ned_m[1] - y_stop) < 0.3
    assert max(abs(c) for c in ap.vehicle.state.vel_ned_mps) < 0.2


def test_datalink_loss_in_sim_time_only_acts_when_enabled():
    ap = _ap(NAV_DLL_ACT=3.0, COM_DL_LOSS_T=5.0)
    _takeoff(ap)
    ap.peer_heartbeat()
    ap.run_for(4.9)
    assert ap.mode == "AUTO.LOITER"
    ap.run_for(0.2)
    assert ap.mode == "AUTO.LAND" and ap.datalink_lost
    ap.peer_heartbeat()
    assert not ap.datalink_lost
    quiet = _ap(COM_DL_LOSS_T=5.0)                     # NAV_DLL_ACT 0: report only
    _takeoff(quiet)
    quiet.peer_heartbeat()
    quiet.run_for(6.0)
    assert quiet.datalink_lost and quiet.mode == "AUTO.LOITER"
