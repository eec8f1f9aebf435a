"""PX4-like commander: flight modes, arming rules, take-off/land/RTL, offboard rules, failsafes.

Pure logic on simulated time (no I/O, no clock): :class:`Autopilot` owns a
:class:`~sitl.autopilot.vehicle.Vehicle`, advances it with :meth:`Autopilot.step`, and runs the commander
every ``commander_period_s`` of simulated time. Every timeout (offboard loss, auto-disarm,
failsafe land) is measured in simulated time, as PX4 does when sped up.

Rules (PX4 behaviour, simplified where noted):

* modes: MANUAL, POSCTL (both hold position: there are no sticks), AUTO.TAKEOFF, AUTO.LOITER
  (Hold), AUTO.LAND, AUTO.RTL, OFFBOARD. Boots in AUTO.LOITER.
* arming is refused during the first ``settle_time_s`` (1 s, "estimate not settled"), when not
  landed, and in OFFBOARD without a setpoint stream; ``force`` (param2 21196) skips the checks.
  Armed on the ground without a take-off for COM_DISARM_PRFLT s: auto-disarm. After landing:
  auto-disarm after COM_DISARM_LAND s.
* OFFBOARD is accepted only while setpoints stream (one received within the last 0.5 s, i.e.
  >= 2 Hz). Setpoints act only while in OFFBOARD. No setpoint for COM_OF_LOSS_T s: failsafe to
  AUTO.LOITER (COM_OBL_RC_ACT 0) and, after SIM_OBL_LAND_T s of that hold, AUTO.LAND; with
  COM_OBL_RC_ACT 4 it lands at once. (PX4 without RC does hold/land the same way.)
* Data link: if peer HEARTBEATs stop for COM_DL_LOSS_T (10 s) the commander reports it and,
  with NAV_DLL_ACT 1/2/3 (default 0: off, as PX4), holds / returns / lands.
* AUTO.LOITER (Hold) entered in flight brakes to a stop first and holds where it stopped.
* AUTO.TAKEOFF climbs to MIS_TAKEOFF_ALT (or the command's altitude) at MPC_TKO_SPEED, then
  switches to AUTO.LOITER. AUTO.LAND descends at MPC_LAND_SPEED holding xy. AUTO.RTL climbs to
  RTL_RETURN_ALT, flies home, lands.
"""

from __future__ import annotations

import math
from dataclasses import replace

from .params import ParamStore
from .vehicle import Vehicle

# PX4 custom modes (px4_custom_mode.h): main << 16 | sub << 24
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = \
    1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

MODES = {
    "MANUAL": (MAIN_MANUAL, 0),
    "POSCTL": (MAIN_POSCTL, 0),
    "AUTO.TAKEOFF": (MAIN_AUTO, SUB_TAKEOFF),
    "AUTO.LOITER": (MAIN_AUTO, SUB_LOITER),
    "AUTO.LAND": (MAIN_AUTO, SUB_LAND),
    "AUTO.RTL": (MAIN_AUTO, SUB_RTL),
    "OFFBOARD": (MAIN_OFFBOARD, 0),
}
_BY_MAIN_SUB = {v: k for k, v in MODES.items()}

# MAV_LANDED_STATE
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4

OFFBOARD_STREAM_MAX_AGE_S = 0.5       # ">= 2 Hz" before the switch is accepted
FORCE_ARM_MAGIC = 21196


def custom_mode_of(mode: str) -> int:
    """PX4 custom_mode word of a mode name: main << 16 | sub << 24."""
    main, sub = MODES[mode]
    return (main << 16) | (sub << 24)


def mode_of_custom(custom_mode: int) -> str | None:
    """Mode name of a PX4 custom_mode (None if the SITL does not implement it)."""
    main = (custom_mode >> 16) & 0xFF
    sub = (custom_mode >> 24) & 0xFF
    if main != MAIN_AUTO:
        sub = 0
    return _BY_MAIN_SUB.get((main, sub))


def mode_of_main_sub(main: int, sub: int) -> str | None:
    if main != MAIN_AUTO:
        sub = 0
    return _BY_MAIN_SUB.get((int(main), int(sub)))


class Autopilot:
    """Vehicle + commander. ``step()`` advances one physics step of simulated time."""

    def __init__(self, vehicle: Vehicle, params: ParamStore | None = None,
                 settle_time_s: float = 1.0, commander_period_s: float = 0.02):
        self.vehicle = vehicle
        self.params = params or ParamStore()
        pc = vehicle.cfg.position_control
        for name, val in (("MPC_TKO_SPEED", pc.takeoff_speed_mps),
                          ("MPC_LAND_SPEED", pc.land_speed_mps),
                          ("MPC_XY_VEL_MAX", pc.xy_vel_max_mps),
                          ("MPC_Z_VEL_MAX_UP", pc.z_vel_max_up_mps),
                          ("MPC_Z_VEL_MAX_DN", pc.z_vel_max_down_mps),
                          ("MPC_TILTMAX_AIR", math.degrees(pc.tilt_max_rad)),
                          ("MPC_THR_HOVER", pc.hover_thrust_norm),
                          ("MPC_XY_VEL_P_ACC", pc.xy_vel_p_acc),
                          ("MPC_XY_VEL_I_ACC", pc.xy_vel_i_acc),
                          ("MPC_XY_VEL_D_ACC", pc.xy_vel_d_acc)):
            self.params.set_internal(name, val)
        self.settle_time_s = settle_time_s
        self.cmd_every = max(1, round(commander_period_s / vehicle.dt_s))
        self.mode = "AUTO.LOITER"
        self.messages: list[tuple[int, str]] = []      # (MAV_SEVERITY, text) for STATUSTEXT
        self.last_setpoint_t_s = -1e9
        self.setpoint_count = 0
        self.offboard_sp: tuple | None = None          # ("attitude", q, thrust, rate_ff) / ...
        self.failsafe_hold_since_s: float | None = None
        self.armed_since_s = 0.0
        self.landed_since_s = 0.0
        self.has_taken_off = False
        self.takeoff_alt_m = 0.0
        self.takeoff_z_sp_m = 0.0
        self.hold_pos_m: tuple | None = None
        self.rtl_phase = ""
        self.landed_state = LANDED_ON_GROUND
        self.braking = False
        self.last_peer_heartbeat_s: float | None = None
        self.datalink_lost = False
        self._sync_params()

    # ------------------------------------------------------------------ time
    @property
    def t_s(self) -> float:
        return self.vehicle.t_s

    @property
    def armed(self) -> bool:
        return self.vehicle.armed

    def step(self) -> None:
        if self.step_vehicle():
            self.update()

    def step_vehicle(self) -> bool:
        """One physics step of the vehicle alone; True if the commander's tick (:meth:`update`,
        which :meth:`step` runs next) falls due after it. Only that tick applies an offboard
        setpoint, so the steps before it do not depend on one that has not yet come."""
        self.vehicle.step()
        return self.vehicle.step_count % self.cmd_every == 0

    def run_for(self, duration_s: float) -> None:
        n = int(round(duration_s / self.vehicle.dt_s))
        for _ in range(n):
            self.step()

    def run_until(self, t_end_s: float) -> None:
        self.run_for(max(t_end_s - self.t_s, 0.0))

    def _say(self, severity: int, text: str) -> None:
        self.messages.append((severity, text))
        del self.messages[:-20]      # bounded: a peer that never reads cannot grow it

    # ------------------------------------------------------------------ parameters
    def set_param(self, name: str, value: float) -> bool:
        if not self.params.set(name, value):
            return False
        self._sync_params()
        if name == "SIM_PAYLOAD" and value >= 0.5:
            self.vehicle.attach_payload()
            self._say(6, "SIM: payload attached")
        return True

    def _sync_params(self) -> None:
        """Push MPC_* values into the onboard position controller."""
        p = self.params
        v = self.vehicle
        v.pos_ctrl.cfg = replace(
            v.pos_ctrl.cfg, xy_vel_max_mps=p["MPC_XY_VEL_MAX"],
            z_vel_max_up_mps=p["MPC_Z_VEL_MAX_UP"], z_vel_max_down_mps=p["MPC_Z_VEL_MAX_DN"],
            tilt_max_rad=math.radians(p["MPC_TILTMAX_AIR"]),
            xy_vel_p_acc=p["MPC_XY_VEL_P_ACC"], xy_vel_i_acc=p["MPC_XY_VEL_I_ACC"],
            xy_vel_d_acc=p["MPC_XY_VEL_D_ACC"])
        self.refresh_readonly_params()

    def refresh_readonly_params(self) -> None:
        """Update the read-only SIM_* values (called before they are sent)."""
        self.params.set_internal("SIM_MASS_KG", self.vehicle.mass_kg)
        self.params.set_internal("SIM_HOVER_THR", self.vehicle.hover_thrust_norm)

    # ------------------------------------------------------------------ arming
    def arm(self, force: bool = False) -> tuple[bool, str]:
        """Arm with PX4-like pre-arm checks; returns (accepted, reason)."""
        if self.armed:
            return True, "already armed"
        if not force:
            if self.t_s < self.settle_time_s:
                return self._deny("Arming denied: estimate not settled")
            if not self.vehicle.landed:
                return self._deny("Arming denied: vehicle not landed")
            if self.mode == "OFFBOARD" and not self.offboard_streaming():
                return self._deny("Arming denied: no offboard signal")
            if self.mode in ("AUTO.LAND", "AUTO.RTL"):
                return self._deny(f"Arming denied: not in {self.mode}")
        self.vehicle.arm()
        self.armed_since_s = self.t_s
        self.has_taken_off = False
        self._say(6, "Armed by external command")
        return True, "armed"

    def _deny(self, text: str) -> tuple[bool, str]:
        self._say(4, text)
        return False, text

    def disarm(self, force: bool = False) -> tuple[bool, str]:
        if not self.armed:
            return True, "already disarmed"
        if not force and not self.vehicle.landed:
            return self._deny("Disarming denied: not landed")
        self.vehicle.disarm()
        self._say(6, "Disarmed")
        if self.mode in ("AUTO.LAND", "AUTO.RTL", "AUTO.TAKEOFF"):
            self._enter("AUTO.LOITER")
        return True, "disarmed"

    # ------------------------------------------------------------------ modes
    def set_mode(self, mode: str) -> tuple[bool, str]:
        if mode not in MODES:
            return False, f"unknown mode {mode}"
        if mode == "OFFBOARD" and not self.offboard_streaming():
            return self._deny("Switching to Offboard denied: no setpoint stream")
        if mode == "AUTO.TAKEOFF":
            return self.takeoff(None)
        if mode in ("AUTO.LAND", "AUTO.RTL") and not self.armed:
            # PX4 accepts and stays on the ground; nothing to do
            self.mode = mode
            return True, "ok"
        self._enter(mode)
        return True, "ok"

    def _enter(self, mode: str) -> None:
        if mode != self.mode:
            self._say(6, f"Mode: {mode}")
        self.mode = mode
        self.failsafe_hold_since_s = None
        v = self.vehicle
        if mode in ("AUTO.LOITER", "POSCTL", "MANUAL"):
            # like PX4's Hold: brake to a stop first, then hold where the vehicle stopped
            self.braking = not v.landed
            self.hold_pos_m = None if self.braking else v.rtk.compensated(
                v.state.pos_ned_m, v.state.vel_ned_mps)[0]
        if mode == "AUTO.LAND":
            p = v.state.pos_ned_m
            self.hold_pos_m = (p[0], p[1], p[2])
        if mode == "AUTO.RTL":
            self.rtl_phase = "climb"

    def takeoff(self, altitude_amsl_m: float | None) -> tuple[bool, str]:
        """NAV_TAKEOFF: climb to the given AMSL altitude, or MIS_TAKEOFF_ALT above home."""
        if not self.armed:
            return self._deny("Takeoff denied: disarm")
        home_alt = self.vehicle.cfg.sensors.home_alt_m
        if altitude_amsl_m is not None and math.isfinite(altitude_amsl_m):
            alt = altitude_amsl_m - home_alt
        else:
            alt = self.params["MIS_TAKEOFF_ALT"]
        if alt < 0.5:
            return self._deny("Takeoff denied: altitude too low")
        self.takeoff_alt_m = alt
        self.takeoff_z_sp_m = self.vehicle.state.pos_ned_m[2]
        p = self.vehicle.state.pos_ned_m
        self.hold_pos_m = (p[0], p[1], -alt)
        self._enter("AUTO.TAKEOFF")
        return True, "ok"

    def land(self) -> tuple[bool, str]:
        self._enter("AUTO.LAND")
        return True, "ok"

    def rtl(self) -> tuple[bool, str]:
        self._enter("AUTO.RTL")
        return True, "ok"

    # ------------------------------------------------------------------ offboard
    def offboard_setpoint(self, sp: tuple) -> None:
        """Record an offboard setpoint (kind, ...); it acts only while in OFFBOARD."""
        self.offboard_sp = sp
        self.last_setpoint_t_s = self.t_s
        self.setpoint_count += 1

    def offboard_streaming(self) -> bool:
        return self.t_s - self.last_setpoint_t_s <= OFFBOARD_STREAM_MAX_AGE_S

    def peer_heartbeat(self) -> None:
        """A ground station / companion HEARTBEAT arrived (the link layer calls this)."""
        self.last_peer_heartbeat_s = self.t_s
        if self.datalink_lost:
            self.datalink_lost = False
            self._say(6, "Data link regained")

    def _check_datalink(self, t: float) -> None:
        """PX4 NAV_DLL_ACT: act once when peer heartbeats stop for COM_DL_LOSS_T (sim time)."""
        p = self.params
        act = round(p["NAV_DLL_ACT"])
        if (self.last_peer_heartbeat_s is None or self.datalink_lost
                or t - self.last_peer_heartbeat_s <= p["COM_DL_LOSS_T"]):
            return
        self.datalink_lost = True
        self._say(4, "Data link lost" + ("" if act else " (no action, NAV_DLL_ACT 0)"))
        if act == 0 or not self.armed or self.vehicle.landed:
            return
        target = {1: "AUTO.LOITER", 2: "AUTO.RTL", 3: "AUTO.LAND"}[act]
        self._say(4, f"Failsafe: data link lost, {target}")
        self._enter(target)

    # ------------------------------------------------------------------ the loop
    def update(self) -> None:
        """Commander tick: failsafes, mode logic, land detection, auto-disarm."""
        v = self.vehicle
        t = self.t_s
        landed = v.landed
        p = self.params
        self._check_datalink(t)

        if self.mode == "OFFBOARD" and t - self.last_setpoint_t_s > p["COM_OF_LOSS_T"]:
            if round(p["COM_OBL_RC_ACT"]) == 4:
                self._say(4, "Failsafe: offboard lost, landing")
                self._enter("AUTO.LAND")
            else:
                self._say(4, "Failsafe: offboard lost, holding")
                self._enter("AUTO.LOITER")
                self.failsafe_hold_since_s = t
        if (self.failsafe_hold_since_s is not None and self.mode == "AUTO.LOITER"
                and p["SIM_OBL_LAND_T"] > 0
                and t - self.failsafe_hold_since_s >= p["SIM_OBL_LAND_T"]):
            self._say(4, "Failsafe: landing after offboard loss")
            self._enter("AUTO.LAND")

        if not self.armed:
            self.landed_state = LANDED_ON_GROUND if landed else LANDED_IN_AIR
            return

        if not landed:
            self.has_taken_off = True
            self.landed_since_s = t
        mode = self.mode
        if mode == "OFFBOARD":
            self._apply_offboard()
        elif mode == "AUTO.TAKEOFF":
            self._run_takeoff()
        elif mode == "AUTO.LAND":
            self._run_land()
        elif mode == "AUTO.RTL":
            self._run_rtl()
        else:  # AUTO.LOITER, POSCTL, MANUAL: hold the captured point; idle on the ground
            if landed:
                v.set_idle()
            elif self.braking:
                pos, vel = v.rtk.compensated(v.state.pos_ned_m, v.state.vel_ned_mps)
                if math.hypot(vel[0], vel[1]) < 0.3 and abs(vel[2]) < 0.3:
                    self.braking = False
                    self.hold_pos_m = pos
                else:
                    v.set_velocity_target((0.0, 0.0, 0.0))
            if not landed and not self.braking and self.hold_pos_m is not None:
                v.set_position_target(self.hold_pos_m)

        # land detector consequences
        if landed and self.has_taken_off and mode in ("AUTO.LAND", "AUTO.RTL", "AUTO.LOITER",
                                                      "POSCTL", "MANUAL"):
            v.set_idle()
            dl = p["COM_DISARM_LAND"]
            if dl >= 0 and t - self.landed_since_s >= dl:
                self.vehicle.disarm()
                self._say(6, "Disarmed after landing")
                self._enter("AUTO.LOITER")
        elif landed and not self.has_taken_off and mode != "OFFBOARD" and mode != "AUTO.TAKEOFF":
            dp = p["COM_DISARM_PRFLT"]
            if dp >= 0 and t - self.armed_since_s >= dp:
                self.vehicle.disarm()
                self._say(6, "Disarmed: no takeoff")
        self.landed_state = self._landed_state(landed)

    def _landed_state(self, landed: bool) -> int:
        if landed:
            return LANDED_ON_GROUND
        if self.mode == "AUTO.TAKEOFF":
            return LANDED_TAKEOFF
        if self.mode == "AUTO.LAND" or (self.mode == "AUTO.RTL" and self.rtl_phase == "land"):
            return LANDED_LANDING
        return LANDED_IN_AIR

    def _apply_offboard(self) -> None:
        sp = self.offboard_sp
        v = self.vehicle
        if sp is None:
            return
        kind = sp[0]
        if kind == "attitude":
            _, q, thrust, rate_ff = sp
            v.set_attitude_target(q, thrust, rate_ff)
        elif kind == "velocity":
            _, vel, yaw = sp
            v.set_velocity_target(vel, yaw)
        elif kind == "position":
            _, pos, vel_ff, yaw = sp
            v.set_position_target(pos, yaw, vel_ff)

    def _run_takeoff(self) -> None:
        v = self.vehicle
        dt = self.cmd_every * v.dt_s
        target_z = -self.takeoff_alt_m
        # ramp the height setpoint at the take-off speed, as PX4's takeoff smoothing does
        self.takeoff_z_sp_m = max(target_z, self.takeoff_z_sp_m - self.params["MPC_TKO_SPEED"] * dt)
        hp = self.hold_pos_m
        v.set_position_target((hp[0], hp[1], self.takeoff_z_sp_m),
                              vel_ff_ned_mps=(0.0, 0.0, -self.params["MPC_TKO_SPEED"]
                                              if self.takeoff_z_sp_m > target_z else 0.0))
        if v.state.pos_ned_m[2] <= target_z + 0.3:
            self._say(6, "Takeoff complete")
            self._enter("AUTO.LOITER")
            self.braking = False
            self.hold_pos_m = (hp[0], hp[1], target_z)

    def _run_land(self) -> None:
        v = self.vehicle
        hp = self.hold_pos_m
        v.set_position_target((hp[0], hp[1], math.nan),
                              vel_ff_ned_mps=(0.0, 0.0, self.params["MPC_LAND_SPEED"]))

    def _run_rtl(self) -> None:
        v = self.vehicle
        p = v.state.pos_ned_m
        ret_z = -max(self.params["RTL_RETURN_ALT"], -p[2])
        if self.rtl_phase == "climb":
            self.rtl_target_z = ret_z
            v.set_position_target((p[0], p[1], ret_z))
            if p[2] <= ret_z + 0.5:
                self.rtl_phase = "return"
        elif self.rtl_phase == "return":
            v.set_position_target((0.0, 0.0, self.rtl_target_z))
            if math.hypot(p[0], p[1]) < 1.0:
                self.rtl_phase = "land"
                self.hold_pos_m = (0.0, 0.0, p[2])
        else:
            v.set_position_target((0.0, 0.0, math.nan),
                                  vel_ff_ned_mps=(0.0, 0.0, self.params["MPC_LAND_SPEED"]))
