"""``flightctl fly``: the 50 Hz offboard runtime (asyncio).

Tasks: the MAVLink link's reader (a callback, never blocks), the control task (fixed 50 Hz on
absolute deadlines, or on the vehicle's clock), the supervisor (the state machine a careful
pilot follows) and a heartbeat/flush task. Signals become an event; shutdown hands control
back to the autopilot, flushes the record and exits.

No zombie setpoints: the only code that sends a setpoint is the control task, right after it
computed it for this tick. If the task stalls, nothing goes out and the autopilot's own
offboard-loss failsafe (COM_OF_LOSS_T) takes over; a setpoint older than ``stall_s`` when it
would leave is dropped, not sent.
"""

from __future__ import annotations

import asyncio
import collections
import enum
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from flightctl.exits import ExitCode
from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.link import MavlinkLink
from flightctl.mission import Mission
from flightctl.runtime.flight_control import FlightControl, Limits, TickInput, VerticalGains
from flightctl.runtime.record import FlightRecord


# streams PX4's onboard link sends that the runtime never reads (trimmed at connect)
UNUSED_STREAMS = (MAV.MAVLINK_MSG_ID_HIGHRES_IMU, MAV.MAVLINK_MSG_ID_ODOMETRY, MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                  MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, MAV.MAVLINK_MSG_ID_ALTITUDE, MAV.MAVLINK_MSG_ID_DISTANCE_SENSOR,
                  MAV.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, MAV.MAVLINK_MSG_ID_VFR_HUD,
                  MAV.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT)


# The vertical loop's defaults are soft because RTK velocity arrives ~0.2 s late (VerticalGains).
# A gains file whose velocity has (almost) no lag, like PX4's EKF estimate (t_d_s ~ 0), gets PX4's
# own vertical gains (MPC_Z_P 1, MPC_Z_VEL_P_ACC 4, MPC_Z_VEL_I_ACC 2): on PX4 SIH the soft loop let
# the altitude wander 0.35-0.58 m over 5 m/s steps, these hold it at ~0.42 m (3 of 3 flights).
UNLAGGED_VELOCITY_S = 0.05
UNLAGGED_VERTICAL = VerticalGains(kp_z=1.0, kp_vz=4.0, ki_vz=2.0)


class State(enum.Enum):
    CONNECTING = "connecting"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    PRIMING = "priming"
    ENTER_OFFBOARD = "enter-offboard"
    MISSION = "mission"
    FAILSAFE_LEVEL = "failsafe-level"
    HANDING_BACK = "handing-back"
    LANDING = "landing"
    DONE = "done"


# states in which the control task streams setpoints
STREAMING = {State.CONNECTING, State.ARMING, State.TAKEOFF, State.PRIMING, State.ENTER_OFFBOARD,
             State.MISSION, State.FAILSAFE_LEVEL}


def _result_text(result: int | None) -> str:
    """``COMMAND_ACK MAV_RESULT_DENIED`` (or no ACK) for a refusal that came without a STATUSTEXT."""
    if result is None:
        return "no COMMAND_ACK"
    entry = MAV.enums["MAV_RESULT"].get(result)
    return f"COMMAND_ACK {entry.name if entry else result}"


class FlightAbort(RuntimeError):
    """The flight cannot go on (one line for the user)."""


@dataclass
class FlyOptions:
    url: str
    controller: str = "rmismc"
    takeoff_alt_m: float | None = None
    land_at_end: bool = True
    clock: str = "wall"  # wall: 50 Hz on the monotonic clock; vehicle: on time_boot_ms; lockstep: on SYSTEM_TIME
    record_dir: Path = Path("runs/fly")
    stale_s: float = 0.3  # telemetry older than this (vehicle time) -> failsafe
    stale_wall_s: float | None = None  # and no telemetry for this long (wall); default: stale_s on the
    #                                    wall clock, 1.5 s when pacing on the vehicle's clock (lockstep
    #                                    vehicles wait for us; a starved CPU is not a lost link)
    stall_s: float = 0.1
    prime_s: float = 1.0
    settle_speed_mps: float = 0.3  # hand-over waits for the autopilot's hold to be this calm for 1 s
    settle_timeout_s: float = 10.0  # ... or this long (vehicle time), whichever first
    failsafe_level_s: float = 1.0
    tilt_saturated_s: float = 3.0
    divergence_mps: float = 3.0
    divergence_s: float = 1.0
    hover_thrust: float | None = None
    velocity_source: str = "local"  # local: LOCAL_POSITION_NED, gps: GPS_RAW_INT
    limits: Limits = field(default_factory=Limits)
    connect_timeout_s: float = 30.0
    arm_timeout_s: float = 60.0
    offboard_timeout_s: float = 5.0
    land_timeout_s: float = 60.0
    live: bool = False
    precise_wait_s: float = 0.0015
    realtime_priority: int = 0  # >0: ask for SCHED_FIFO at this priority (needs CAP_SYS_NICE); 0: normal
    raw_tlog: bool = True
    velocity_command: bool = False  # fly the mission with PX4's own velocity controller instead
    vertical: VerticalGains | None = None  # None: by the gains file's velocity lag (see UNLAGGED_VERTICAL)
    trim_streams: bool = True  # ask the autopilot to stop streams the runtime never reads (CPU at speed factor > 1)
    system_id: int | None = None  # ours; None: the vehicle's (a component of the vehicle we fly)
    component_id: int = codec.COMPANION_COMPONENT_ID
    target_system: int | None = None  # the vehicle to fly when several share the link; None: the first heard
    baud: int | None = None  # serial links whose URL gives no baud rate


@dataclass
class Telemetry:
    """Latest values from the vehicle; written only by the link callback."""

    system_id: int | None = None  # the vehicle's autopilot: system and component of its HEARTBEAT
    component_id: int | None = None
    heartbeat: codec.Heartbeat | None = None
    heartbeat_wall_s: float = -math.inf
    attitude: codec.Attitude | None = None
    attitude_wall_s: float = -math.inf
    position: codec.LocalPosition | None = None
    position_wall_s: float = -math.inf
    gps: codec.GpsVelocity | None = None
    landed_state: int = MAV.MAV_LANDED_STATE_UNDEFINED
    autopilot_thrust: float | None = None  # ATTITUDE_TARGET thrust: the autopilot's own collective
    vehicle_time_s: float = 0.0
    out_of_order: int = 0
    acks: dict = field(default_factory=dict)
    statustext: list = field(default_factory=list)
    params: dict = field(default_factory=dict)


class FlightApp:
    def __init__(self, design, mission: Mission, options: FlyOptions, clock: Callable[[], float] = time.monotonic,
                 console=None):
        self.design = design
        self.mission = mission
        self.opt = options
        self.clock = clock
        self.console = console
        self.tm = Telemetry()
        self.state = State.CONNECTING
        self.exit_reason = ""
        self.exit_code = ExitCode.OK
        self.fc: FlightControl | None = None
        self.dt_s = design.dt_s
        options.record_dir.mkdir(parents=True, exist_ok=True)
        self.record = FlightRecord(options.record_dir / "flight.csv")
        self.link = MavlinkLink(options.url, self._on_message,
                                tlog=options.record_dir / "flight.tlog" if options.raw_tlog else None, clock=clock,
                                system_id=options.system_id, component_id=options.component_id, baud=options.baud)
        self._tick_event = asyncio.Event()
        self._next_vehicle_tick_s = 0.0
        self._last_tick_vehicle_s = -math.inf
        self._stop = asyncio.Event()
        self._state_entered_s = 0.0
        self._mission_t0: float | None = None
        self._mission_origin: tuple[float, float] | None = None  # where the mission started (NED, m)
        self._primed_since: float | None = None
        self._last_pos_used_s = -math.inf
        self._tilt_saturated_since: float | None = None
        self._divergent_since: float | None = None
        self._failsafe_since: float | None = None
        self._handed_to_pilot = False
        self._mode_acked: tuple[str, float] | None = None  # (mode, wall time) of the last accepted change
        self._held_attitude: tuple[float, float] | None = None  # what we ask for while the switch is pending
        self.stats = {"ticks": 0, "sent": 0, "overruns": 0, "dropped_stale_setpoints": 0, "stale_events": 0,
                      "recovered_ticks": 0,
                      "lateness_s": collections.deque(maxlen=3000)}
        self._latency_s = 0.0
        self._last_tick_wall: float | None = None
        self._last_trigger_wall = 0.0
        self.last_output = None

    # ---------------------------------------------------------------- telemetry in
    def _on_message(self, msg, arrival_s: float) -> None:
        tm = self.tm
        value = codec.decode(msg, tm.system_id)
        kind = msg.get_type()
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if isinstance(value, codec.Heartbeat):
            if tm.system_id is None and self.opt.target_system in (None, value.system_id):
                tm.system_id, tm.component_id = source  # the autopilot: its mode, its telemetry
                self.link.follow_vehicle(value.system_id)
            if source == (tm.system_id, tm.component_id):
                tm.heartbeat, tm.heartbeat_wall_s = value, arrival_s
            return
        if tm.system_id is not None and source != (tm.system_id, tm.component_id):
            return  # another vehicle, or another component of ours (a camera, a second companion)
        t_boot = getattr(msg, "time_boot_ms", None)
        if t_boot is not None:
            tm.vehicle_time_s = max(tm.vehicle_time_s, t_boot / 1000.0)
        if isinstance(value, codec.Attitude):
            if tm.attitude and value.time_boot_s < tm.attitude.time_boot_s:
                tm.out_of_order += 1  # an old datagram overtaken on the way: never use it
                return
            tm.attitude, tm.attitude_wall_s = value, arrival_s
            if self.opt.clock == "vehicle" and value.time_boot_s + 1e-6 >= self._next_vehicle_tick_s:
                self._trigger(arrival_s)
        elif isinstance(value, codec.LocalPosition):
            if tm.position and value.time_boot_s < tm.position.time_boot_s:
                tm.out_of_order += 1
                return
            tm.position, tm.position_wall_s = value, arrival_s
        elif isinstance(value, codec.GpsVelocity):
            tm.gps = value
        elif kind == "SYSTEM_TIME" and self.opt.clock == "lockstep":
            # one tick per lockstep batch; a periodic SYSTEM_TIME of the same instant is no new batch
            if msg.time_boot_ms / 1000.0 > self._last_tick_vehicle_s:
                self._last_tick_vehicle_s = msg.time_boot_ms / 1000.0
                self._trigger(arrival_s)
        elif kind == "ATTITUDE_TARGET":
            if math.isfinite(msg.thrust) and 0.0 < msg.thrust < 1.0:
                tm.autopilot_thrust = msg.thrust
        elif kind == "EXTENDED_SYS_STATE":
            tm.landed_state = msg.landed_state
        elif kind == "COMMAND_ACK":
            tm.acks[msg.command] = msg.result
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
            tm.statustext.append(text.strip("\x00"))
            del tm.statustext[:-20]
        elif kind == "PARAM_VALUE":
            tm.params[msg.param_id.strip("\x00") if isinstance(msg.param_id, str) else msg.param_id] = msg.param_value

    def _trigger(self, arrival_s: float) -> None:
        self._last_trigger_wall = arrival_s
        self._tick_event.set()

    # ---------------------------------------------------------------- helpers
    def _say(self, text: str) -> None:
        if self.console is not None:
            self.console.print(f"[bold cyan]flightctl[/bold cyan] {text}")

    def _now(self) -> float:
        """Mission/state time: the vehicle's clock when we pace on it, else monotonic."""
        return self.tm.vehicle_time_s if self.opt.clock != "wall" else self.clock()

    def _enter(self, state: State) -> None:
        if state is not self.state:
            self._say(f"{self.state.value} -> {state.value}")
        self.state = state
        self._state_entered_s = self._now()

    def _send(self, msg) -> None:
        self.link.send(msg)

    def _target(self) -> int:
        return self.tm.system_id or 1

    def _mode(self) -> str:
        """The vehicle's mode: its last heartbeat, unless an accepted mode change is newer."""
        if self._mode_acked is not None and self.tm.heartbeat_wall_s <= self._mode_acked[1]:
            return self._mode_acked[0]
        return self.tm.heartbeat.mode if self.tm.heartbeat else ""

    async def _command(self, command: int, *params: float, timeout_s: float = 1.0, retries: int = 3) -> int | None:
        """COMMAND_LONG with PX4/MAVSDK-style retries; returns the MAV_RESULT or None on time-out."""
        for attempt in range(retries):
            self.tm.acks.pop(command, None)
            self._send(codec.command_long(self._target(), command, *params, confirmation=attempt))
            t_end = self.clock() + timeout_s
            while self.clock() < t_end:
                if command in self.tm.acks:
                    result = self.tm.acks.pop(command)
                    if result != MAV.MAV_RESULT_IN_PROGRESS:
                        return result
                await asyncio.sleep(0.01)
        return None

    async def _set_mode(self, mode: str, timeout_s: float = 3.0, trust_ack: bool = False) -> bool:
        """Request a PX4 mode; True once the heartbeat shows it (or, with ``trust_ack``, once
        the autopilot accepted it: its heartbeat may come up to a second later)."""
        custom = codec.px4_custom_mode(mode)
        t_end = self.clock() + timeout_s
        while self.clock() < t_end:
            result = await self._command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                         (custom >> 16) & 0xFF, (custom >> 24) & 0xFF, timeout_s=0.5, retries=1)
            if trust_ack and result == MAV.MAV_RESULT_ACCEPTED:
                self._mode_acked = (mode, self.clock())
                return True
            # the heartbeat, not the ack, is the truth about the mode
            for _ in range(50):
                if self._mode() == mode:
                    return True
                await asyncio.sleep(0.01)
            if result not in (None, MAV.MAV_RESULT_ACCEPTED, MAV.MAV_RESULT_TEMPORARILY_REJECTED):
                return False
        return self._mode() == mode

    # ---------------------------------------------------------------- the tick
    def _tick_input(self) -> TickInput | None:
        tm = self.tm
        if tm.attitude is None:
            return None
        if self.opt.velocity_source == "gps":
            if tm.gps is None or tm.position is None:
                return None
            vn, ve = tm.gps.vn_mps, tm.gps.ve_mps
            fresh_t = tm.gps.time_boot_s
        else:
            if tm.position is None:
                return None
            vn, ve = tm.position.vn_mps, tm.position.ve_mps
            fresh_t = tm.position.time_boot_s
        fresh = fresh_t > self._last_pos_used_s
        self._last_pos_used_s = fresh_t
        a, p = tm.attitude, tm.position
        if self.state is State.MISSION and self._mission_t0 is not None:
            if self._mission_origin is None:
                self._mission_origin = (p.x_m, p.y_m)
            rel = (p.x_m - self._mission_origin[0], p.y_m - self._mission_origin[1])
            tvn, tve = self.mission.target(self._now() - self._mission_t0, rel)
        else:
            tvn = tve = 0.0
        return TickInput(a.roll_rad, a.pitch_rad, a.yaw_rad, vn, ve, p.vd_mps, p.z_m, fresh, tvn, tve)

    @property
    def _stale_wall_s(self) -> float:
        if self.opt.stale_wall_s is not None:
            return self.opt.stale_wall_s
        return self.opt.stale_s if self.opt.clock == "wall" else max(1.5, self.opt.stale_s)

    def _stale(self, wall_now: float) -> bool:
        """Attitude or position too old: by the vehicle's clock (their timestamps) and, since a
        silent link stops that clock, by the wall clock since they arrived."""
        tm = self.tm
        limit = self._stale_wall_s
        if wall_now - tm.attitude_wall_s > limit or wall_now - tm.position_wall_s > limit:
            return True
        if self.opt.clock != "wall":
            return tm.vehicle_time_s - min(tm.attitude.time_boot_s, tm.position.time_boot_s) > self.opt.stale_s
        return False

    def control_tick(self, wall_now: float, deadline: float) -> None:
        """One tick: read the latest telemetry, compute, send (or not), record."""
        self.stats["ticks"] += 1
        inp = self._tick_input()
        state = self.state
        out = None
        sent = False
        if inp is not None and self.fc is not None:
            stale = self._stale(wall_now)
            if state is State.MISSION and stale:
                self.stats["stale_events"] += 1
                self._failsafe_since = self.clock()  # wall time: the vehicle's clock is what went silent
                self._enter(State.FAILSAFE_LEVEL)
                self.exit_reason = "telemetry stale: levelled, then handed back to the autopilot's hold"
                self.exit_code = ExitCode.FAILSAFE
                state = self.state
            if state is State.MISSION and self._mode() != "OFFBOARD":
                pass  # the pilot or GCS took the vehicle: not one more setpoint (the supervisor ends the flight)
            elif state is State.MISSION:
                out = self.fc.tick(inp)
                if not self.opt.velocity_command:  # with --px4-velocity our attitude output is not flown:
                    self._check_health(inp, out)   # its tilt limit and estimate say nothing about the vehicle
            elif state is State.FAILSAFE_LEVEL:
                out = self.fc.level_hold(inp)
            elif state is State.ENTER_OFFBOARD:
                # the switch may take effect any tick now: keep asking for the attitude the
                # vehicle had when we asked for it (following the measured attitude would decay it)
                if self._held_attitude is None:
                    self._held_attitude = (inp.roll_rad, inp.pitch_rad)
                self.fc.engage(inp)
                out = self.fc.hold_attitude(inp, *self._held_attitude)
            elif state in STREAMING:
                self.fc.engage(inp)  # follow the vehicle until we take over
                if self.tm.autopilot_thrust is not None and self.opt.hover_thrust is None and self._mode() == "AUTO.LOITER":
                    # while the autopilot holds, its collective is the hover thrust (PX4's estimate)
                    self.fc.set_hover_thrust(0.9 * self.fc.hover_thrust_initial + 0.1 * self.tm.autopilot_thrust)
                out = self.fc.hold_attitude(inp, inp.roll_rad, inp.pitch_rad)
            if out is not None and self.state in STREAMING:
                if self.clock() - wall_now > self.opt.stall_s:
                    self.stats["dropped_stale_setpoints"] += 1  # never send a setpoint from the past
                else:
                    ms = round(self.tm.vehicle_time_s * 1000)  # the batch stamp exactly (int() truncates 4.18 s to 4179)
                    if self.opt.velocity_command and state is State.MISSION:
                        self._send(codec.velocity_target(ms, self._target(), inp.target_vn_mps,
                                                         inp.target_ve_mps, 0.0, self.fc.yaw_hold_rad,
                                                         z_m=self.fc.z_hold_m))
                    else:
                        self._send(codec.attitude_target(ms, self._target(), out.roll_sp_rad,
                                                         out.pitch_sp_rad, out.yaw_sp_rad, out.thrust_norm))
                    sent = True
                    self.stats["sent"] += 1
                    arrival = self._last_trigger_wall if self.opt.clock != "wall" else self.tm.attitude_wall_s
                    self._latency_s = self.clock() - arrival
        self.last_output = out
        if inp is not None:  # nothing to record before the first attitude and position
            self._record(inp, out, sent, wall_now, deadline)

    def _check_health(self, inp: TickInput, out) -> None:
        now = self._now()
        if out.tilt_limited:
            self._tilt_saturated_since = self._tilt_saturated_since if self._tilt_saturated_since is not None else now
        else:
            self._tilt_saturated_since = None
        est_f = self.fc.forward.estimate[2]
        est_r = self.fc.right.estimate[2]
        diverging = abs(est_f - out.v_fwd_mps) > self.opt.divergence_mps or abs(est_r - out.v_right_mps) > self.opt.divergence_mps
        self._divergent_since = (self._divergent_since if self._divergent_since is not None else now) if diverging else None
        why = None
        if self._tilt_saturated_since is not None and now - self._tilt_saturated_since > self.opt.tilt_saturated_s:
            why = f"tilt saturated for more than {self.opt.tilt_saturated_s:g} s"
        elif self._divergent_since is not None and now - self._divergent_since > self.opt.divergence_s:
            why = "velocity estimate diverging from the measurement"
        if why:
            self.exit_reason = f"{why}: handed back to the autopilot's hold"
            self.exit_code = ExitCode.FAILSAFE
            self._enter(State.HANDING_BACK)

    def _record(self, inp, out, sent, wall_now, deadline) -> None:
        tm = self.tm
        row = {"t_s": f"{self._now():.4f}", "wall_s": f"{wall_now:.6f}", "vehicle_time_s": f"{tm.vehicle_time_s:.3f}",
               "mode": self._mode(), "state": self.state.value, "sent": int(sent),
               "tick_lateness_s": f"{wall_now - deadline:.6f}", "overruns": self.stats["overruns"],
               "cpu_s": f"{time.process_time():.4f}",  # this process's CPU time, for the loop's cost
               "airborne": int(tm.landed_state in (MAV.MAV_LANDED_STATE_IN_AIR, MAV.MAV_LANDED_STATE_TAKEOFF,
                                                   MAV.MAV_LANDED_STATE_LANDING))}
        if sent:
            row["latency_s"] = f"{self._latency_s:.6f}"
        if self._last_tick_wall is not None:
            row["tick_period_s"] = f"{wall_now - self._last_tick_wall:.6f}"
        self._last_tick_wall = wall_now
        if inp is not None:
            row.update(roll_rad=inp.roll_rad, pitch_rad=inp.pitch_rad, yaw_rad=inp.yaw_rad, vn_mps=inp.vn_mps,
                       ve_mps=inp.ve_mps, vd_mps=inp.vd_mps, z_m=inp.z_m, velocity_fresh=int(inp.velocity_fresh),
                       target_vn_mps=inp.target_vn_mps, target_ve_mps=inp.target_ve_mps,
                       x_m=tm.position.x_m, y_m=tm.position.y_m,
                       velocity_age_s=f"{tm.vehicle_time_s - tm.position.time_boot_s:.3f}")
        if out is not None:
            f, r = self.fc.forward, self.fc.right
            row.update(roll_sp_rad=out.roll_sp_rad, pitch_sp_rad=out.pitch_sp_rad, yaw_sp_rad=out.yaw_sp_rad,
                       thrust_norm=out.thrust_norm, hover_thrust=self.fc.hover_thrust,
                       target_fwd_mps=out.target_fwd_mps, target_right_mps=out.target_right_mps,
                       v_fwd_mps=out.v_fwd_mps, v_right_mps=out.v_right_mps, u_fwd_rad=out.u_fwd_rad,
                       u_right_rad=out.u_right_rad, tilt_limited=int(out.tilt_limited),
                       ref_fwd_v_mps=f.v_ref_mps, ref_right_v_mps=r.v_ref_mps, sigma_fwd=f.sigma, sigma_right=r.sigma,
                       **{f"est_fwd_{k}": v for k, v in zip(("theta_rad", "a_mps2", "v_mps", "vd_mps"), f.estimate)},
                       **{f"est_right_{k}": v for k, v in zip(("theta_rad", "a_mps2", "v_mps", "vd_mps"), r.estimate)})
        self.record.write(row, wall_now)

    # ---------------------------------------------------------------- control task
    async def _control_task(self) -> None:
        if self.opt.clock == "wall":
            await self._control_wall()
        else:
            await self._control_vehicle_clock()

    async def _control_wall(self) -> None:
        period = self.dt_s
        t0 = self.clock()
        k = 0
        while not self._done():
            k += 1
            deadline = t0 + k * period
            # sleep coarse on the event loop, then a short precise blocking wait
            coarse = deadline - self.clock() - self.opt.precise_wait_s
            if coarse > 0:
                await asyncio.sleep(coarse)
            rest = deadline - self.clock()
            if rest > 0:
                time.sleep(rest)
            now = self.clock()
            if now - deadline > period:  # missed whole periods: count them, do not burst
                missed = int((now - deadline) / period)
                self.stats["overruns"] += missed
                k += missed
            self.stats["lateness_s"].append(now - deadline)
            self.control_tick(now, deadline)

    async def _control_vehicle_clock(self) -> None:
        """Tick on the vehicle's clock: per lockstep batch (SYSTEM_TIME) or per period of
        time_boot_ms. A lost trigger (corrupt datagram) is recovered after ``recovery_s`` of
        wall time if newer telemetry arrived, well inside the SITL's lockstep timeout; no
        telemetry at all for ``stale_s`` still runs a tick, so the stale failsafe fires."""
        recovery_s = min(0.05, self._stale_wall_s / 2)
        while not self._done():
            try:
                await asyncio.wait_for(self._tick_event.wait(), timeout=recovery_s)
            except asyncio.TimeoutError:
                now = self.clock()
                newer = self.tm.vehicle_time_s > self._last_tick_vehicle_s
                silent = now - max(self.tm.attitude_wall_s, self.tm.position_wall_s) > self._stale_wall_s
                # a silent vehicle matters only while we stream (the stale failsafe); after the
                # hand-back a locked SITL waits for nobody and there is nothing new to record
                if newer or (silent and self.state in STREAMING):
                    self._last_tick_vehicle_s = max(self._last_tick_vehicle_s, self.tm.vehicle_time_s)
                    self.stats["recovered_ticks"] += int(newer)
                    self.control_tick(now, now)
                continue
            self._tick_event.clear()
            if self.opt.clock == "vehicle":
                # tick on the sample nearest each period boundary of the vehicle's clock: the next
                # tick takes any sample past the midpoint to the next boundary. (Waiting for a sample
                # at or past the boundary skips whole periods when the attitude stream runs at the
                # loop rate with jitter, as PX4's does under load: 0.059 misses 0.060, 0.081 is next.)
                self._next_vehicle_tick_s = (round(self.tm.vehicle_time_s / self.dt_s) + 0.5) * self.dt_s
                self._last_tick_vehicle_s = self.tm.vehicle_time_s
            now = self.clock()
            self.control_tick(now, self._last_trigger_wall)

    def _done(self) -> bool:
        return self.state is State.DONE

    # ---------------------------------------------------------------- supervisor
    async def _supervisor(self) -> None:
        try:
            await self._connect()
            if self.opt.takeoff_alt_m is not None:
                await self._arm_and_take_off()
            await self._enter_offboard()
            await self._fly_mission()
        except FlightAbort as exc:
            self.exit_reason = str(exc)
            if not self.exit_code:
                self.exit_code = ExitCode.OK if self._stop.is_set() else ExitCode.NOT_FLOWN
        except asyncio.CancelledError:
            raise
        await self._finish()

    async def _wait(self, cond: Callable[[], bool], timeout_s: float, what: str | Callable[[], str]) -> None:
        """Wait (wall clock) for ``cond``; ``what`` (or what it returns at the time-out) names it."""
        t_end = self.clock() + timeout_s
        while not cond():
            if self._stop.is_set():
                raise FlightAbort("stopped by signal")
            if self.clock() > t_end:
                text = what() if callable(what) else what
                raise FlightAbort(f"timed out after {timeout_s:g} s waiting for {text}")
            await asyncio.sleep(0.01)

    async def _connect(self) -> None:
        self._enter(State.CONNECTING)
        await self._wait(lambda: self.tm.heartbeat is not None, self.opt.connect_timeout_s, self._no_vehicle_text)
        hb = self.tm.heartbeat
        self._say(f"vehicle {hb.system_id}: autopilot {hb.autopilot}, type {hb.vehicle_type}, mode {hb.mode}")
        # ask for the streams at the loop rate: PX4 sends LOCAL_POSITION_NED at ~30 Hz on the onboard link
        rate = 1.0 / self.dt_s
        for msg_id, hz in ((MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate), (MAV.MAVLINK_MSG_ID_ATTITUDE, rate),
                           (MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10.0)):
            self._send(codec.message_interval(self._target(), msg_id, hz))
        if self.opt.trim_streams:
            # PX4's onboard link sends ~420 messages/s, of which we read ~115: at PX4_SIM_SPEED_FACTOR 5
            # parsing the rest costs more CPU than the controller (interval -1 disables a stream)
            for msg_id in UNUSED_STREAMS:
                self._send(codec.message_interval(self._target(), msg_id, 0.0))
        self._send(codec.param_request_read(self._target(), "MPC_THR_HOVER"))
        await self._wait(lambda: self.tm.attitude is not None and self.tm.position is not None,
                         self.opt.connect_timeout_s, "attitude and local position (a valid estimate)")
        wall0, vehicle0 = self.clock(), self.tm.vehicle_time_s
        await asyncio.sleep(0.3)
        rate = (self.tm.vehicle_time_s - vehicle0) / max(self.clock() - wall0, 1e-3)
        if self.opt.clock == "wall" and rate > 1.5:
            # PX4 SITL in lockstep with PX4_SIM_SPEED_FACTOR > 1: 50 Hz of wall time would be a
            # fraction of the loop rate on the vehicle, and its timeouts would not be ours
            raise FlightAbort(f"the vehicle's clock runs {rate:.1f}x faster than wall time (a sped-up SITL): "
                              "use --clock vehicle")
        hover = self.opt.hover_thrust or float(self.tm.params.get("MPC_THR_HOVER", 0.5))
        vertical = self.opt.vertical or (UNLAGGED_VERTICAL if self.design.gains.model.t_d_s < UNLAGGED_VELOCITY_S
                                         else VerticalGains())
        self.fc = FlightControl(self.design, self.opt.controller, self.opt.limits, vertical=vertical, hover_thrust=hover)
        self._say(f"hover thrust {hover:.3f}, controller {self.opt.controller}")

    def _no_vehicle_text(self) -> str:
        which = f"system {self.opt.target_system}" if self.opt.target_system is not None else "a vehicle"
        error = f" (last link error: {self.link.counters.last_error})" if self.link.counters.last_error else ""
        return f"a HEARTBEAT from {which} on {self.link.endpoint}{error}"

    async def _arm_and_take_off(self) -> None:
        self._enter(State.ARMING)
        alt = self.opt.takeoff_alt_m
        self._send(codec.param_set(self._target(), "MIS_TAKEOFF_ALT", alt))
        backoff, t_end = 0.5, self.clock() + self.opt.arm_timeout_s
        while not (self.tm.heartbeat and self.tm.heartbeat.armed):
            n_text = len(self.tm.statustext)
            result = await self._command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if result == MAV.MAV_RESULT_ACCEPTED:
                await self._wait(lambda: self.tm.heartbeat.armed, 3.0, "the armed flag")
                break
            # PX4 (v1.14+) reports arming-check failures as EVENTs, not STATUSTEXT: name the ACK then
            new_text = self.tm.statustext[n_text:] if len(self.tm.statustext) > n_text else []
            reason = new_text[-1] if new_text else _result_text(result)
            if self.clock() + backoff > t_end:
                raise FlightAbort(f"arming refused for {self.opt.arm_timeout_s:g} s: {reason}")
            self._say(f"arming refused ({reason}); retrying in {backoff:g} s")
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, 4.0)
        self._enter(State.TAKEOFF)
        # right after boot PX4 may also refuse the take-off for a moment: retry like the arming
        for attempt in range(5):
            result = await self._command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
            if result == MAV.MAV_RESULT_ACCEPTED:
                break
            if result not in (None, MAV.MAV_RESULT_TEMPORARILY_REJECTED) or attempt == 4:
                raise FlightAbort(f"takeoff refused ({_result_text(result)})")
            self._say(f"takeoff refused ({_result_text(result)}); retrying in {0.5 * 2 ** attempt:g} s")
            await asyncio.sleep(0.5 * 2 ** attempt)
        # PX4's take-off altitude is over home; right after boot the estimator's z origin can sit
        # off the ground (seen: 0.8 m), so accept the height over where we armed as well
        z_armed = self.tm.position.z_m if self.tm.position is not None else 0.0

        def climbed() -> bool:
            z = self.tm.position.z_m
            return max(-z, z_armed - z) > 0.9 * alt

        await self._wait(lambda: climbed() and self._mode() == "AUTO.LOITER", 60.0,
                         lambda: f"takeoff to {alt:g} m (at {-self.tm.position.z_m:.1f} m, mode {self._mode()})")

    async def _enter_offboard(self) -> None:
        self._enter(State.PRIMING)
        # PX4 refuses OFFBOARD unless setpoints already stream; stream for prime_s first
        t0 = self._now()
        await self._wait(lambda: self.stats["sent"] > 0 and self._now() - t0 >= self.opt.prime_s, 30.0,
                         "setpoints to stream")
        # like a pilot, take over a settled hover: the autopilot's hold may still be braking
        # after take-off (or fighting a gust); give it up to settle_timeout_s
        settled_since = None
        t_end = self._now() + self.opt.settle_timeout_s
        while self._now() < t_end and not self._stop.is_set():
            p = self.tm.position
            calm = p is not None and math.hypot(p.vn_mps, p.ve_mps) < self.opt.settle_speed_mps
            settled_since = (settled_since if settled_since is not None else self._now()) if calm else None
            if settled_since is not None and self._now() - settled_since >= 1.0:
                break
            await asyncio.sleep(0.01)
        self._enter(State.ENTER_OFFBOARD)
        if not await self._set_mode("OFFBOARD", self.opt.offboard_timeout_s, trust_ack=True):
            reason = self.tm.statustext[-1] if self.tm.statustext else "no reason given"
            raise FlightAbort(f"the vehicle did not enter OFFBOARD ({reason})")
        self._enter(State.MISSION)
        self._mission_t0 = self._now()
        self._say(f"OFFBOARD: flying mission {self.mission.name!r} ({self.mission.duration_s:g} s)")

    async def _fly_mission(self) -> None:
        while self.state is State.MISSION:
            if self._stop.is_set():
                self.exit_reason = "signal: hold, then land"
                self._enter(State.HANDING_BACK)
                break
            if self._mode() != "OFFBOARD":
                # the pilot or GCS took the vehicle: stop commanding at once
                self.exit_reason = f"mode taken away ({self._mode()}): stopped commanding"
                self.exit_code = ExitCode.TAKEN_OVER
                self._handed_to_pilot = True
                self._enter(State.HANDING_BACK)
                return
            if self._now() - self._mission_t0 >= self.mission.duration_s:
                self.exit_reason = "mission complete"
                self._enter(State.HANDING_BACK)
                break
            await asyncio.sleep(0.005)
        while self.state is State.FAILSAFE_LEVEL:
            if self.clock() - self._failsafe_since >= self.opt.failsafe_level_s:
                self._enter(State.HANDING_BACK)
            await asyncio.sleep(0.005)

    async def _finish(self) -> None:
        """Hand control back: hold, then land if asked; never fight a pilot who took over."""
        if self.state is not State.DONE:
            self._enter(State.HANDING_BACK)
        if not self._handed_to_pilot and self.tm.heartbeat is not None and self.tm.heartbeat.armed:
            if self._mode() in ("OFFBOARD", ""):
                await self._set_mode("AUTO.LOITER", 3.0)
            completed = self.exit_reason == "mission complete"
            if (completed and self.opt.land_at_end) or self._stop.is_set():
                self._enter(State.LANDING)
                if await self._set_mode("AUTO.LAND", 3.0):
                    try:
                        await self._wait_landed()
                    except FlightAbort:
                        pass
        self._enter(State.DONE)

    async def _wait_landed(self) -> None:
        t_end = self.clock() + self.opt.land_timeout_s
        while self.clock() < t_end:
            hb = self.tm.heartbeat
            if (hb and not hb.armed) or self.tm.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND:
                return
            if self._mode() not in ("AUTO.LAND", "AUTO.LOITER"):
                return  # someone else is flying it now
            await asyncio.sleep(0.05)

    # ---------------------------------------------------------------- housekeeping
    async def _housekeeping(self) -> None:
        while not self._done():
            self._send(codec.heartbeat())
            self.link.flush_log()
            if self.console is not None and self.opt.live:
                self._live()
            await asyncio.sleep(1.0)

    def _live(self) -> None:
        out, tm = self.last_output, self.tm
        if out is None or tm.position is None:
            return
        lat = list(self.stats["lateness_s"])[-50:]
        jitter = (max(lat) - min(lat)) * 1000 if lat else 0.0
        self.console.print(f"{self.state.value:>14} {self._mode():<12} v_fwd {out.v_fwd_mps:+6.2f}/{out.target_fwd_mps:+6.2f}"
                           f" v_right {out.v_right_mps:+6.2f}/{out.target_right_mps:+6.2f} m/s"
                           f" tilt {math.degrees(math.hypot(out.roll_sp_rad, out.pitch_sp_rad)):5.1f} deg"
                           f" alt {-tm.position.z_m:5.1f} m jitter {jitter:.2f} ms")

    def _set_realtime(self) -> None:
        """SCHED_FIFO like a flight-control thread, when asked and allowed; a note otherwise."""
        if self.opt.realtime_priority <= 0:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.opt.realtime_priority))
            self._say(f"real-time scheduling: SCHED_FIFO priority {self.opt.realtime_priority}")
        except (AttributeError, PermissionError, OSError) as exc:
            self._say(f"real-time scheduling not available ({exc.__class__.__name__}); running at normal priority")

    async def run(self) -> int:
        self._set_realtime()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, self._stop.set)
            except (NotImplementedError, RuntimeError):  # not the main thread (tests)
                pass
        await self.link.open()
        tasks = [asyncio.create_task(self._control_task(), name="control"),
                 asyncio.create_task(self._housekeeping(), name="housekeeping")]
        try:
            await self._supervisor()
        finally:
            self._enter(State.DONE)
            self._tick_event.set()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            self.record.close()
            self.link.close()
        if not self.exit_reason:
            self.exit_reason = "done"
        return self.exit_code

    def request_stop(self) -> None:
        self._stop.set()
