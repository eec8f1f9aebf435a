"""Once the vehicle answers: ask for the streams the loop needs, read its hover thrust, check its
clock, and build the flight control for it."""

from __future__ import annotations

import asyncio
from typing import Callable

from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.offboard import CommandRefused, Offboard
from flightctl.runtime.flight_control import FlightControl, VerticalGains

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


class VehicleSetup:
    def __init__(self, opt, design, tm, link, on_flight_control: Callable[[FlightControl], None],
                 wall: Callable[[], float], say: Callable[[str], None]):
        self.opt = opt
        self.design = design
        self.tm = tm
        self.link = link
        self.on_flight_control = on_flight_control
        self.wall = wall
        self.say = say

    def no_vehicle_text(self) -> str:
        which = f"system {self.opt.target_system}" if self.opt.target_system is not None else "a vehicle"
        error = f" (last link error: {self.link.counters.last_error})" if self.link.counters.last_error else ""
        return f"a HEARTBEAT from {which} on {self.link.endpoint}{error}"

    async def connected(self, offboard: Offboard, stop: asyncio.Event) -> None:
        target, send = offboard.target(), offboard.send
        # ask for the streams at the loop rate: PX4 sends LOCAL_POSITION_NED at ~30 Hz on the onboard link
        rate = 1.0 / self.design.dt_s
        for msg_id, hz in ((MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate), (MAV.MAVLINK_MSG_ID_ATTITUDE, rate),
                           (MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10.0)):
            send(codec.message_interval(target, msg_id, hz))
        if self.opt.trim_streams:
            # PX4's onboard link sends ~420 messages/s, of which we read ~115: at PX4_SIM_SPEED_FACTOR 5
            # parsing the rest costs more CPU than the controller
            for msg_id in UNUSED_STREAMS:
                send(codec.message_interval(target, msg_id, 0.0))
        send(codec.param_request_read(target, "MPC_THR_HOVER"))
        await offboard.wait_for(lambda: self.tm.attitude is not None and self.tm.position is not None,
                                self.opt.connect_timeout_s, "attitude and local position (a valid estimate)", stop)
        wall0, vehicle0 = self.wall(), self.tm.vehicle_time_s
        await asyncio.sleep(0.3)
        speed = (self.tm.vehicle_time_s - vehicle0) / max(self.wall() - wall0, 1e-3)
        if self.opt.clock == "wall" and speed > 1.5:
            # PX4 SITL in lockstep with PX4_SIM_SPEED_FACTOR > 1: 50 Hz of wall time would be a
            # fraction of the loop rate on the vehicle, and its timeouts would not be ours
            raise CommandRefused(f"the vehicle's clock runs {speed:.1f}x faster than wall time (a sped-up SITL): "
                                 "use --clock vehicle")
        hover = self.opt.hover_thrust or float(self.tm.params.get("MPC_THR_HOVER", 0.5))
        vertical = self.opt.vertical or (UNLAGGED_VERTICAL if self.design.gains.model.t_d_s < UNLAGGED_VELOCITY_S
                                         else VerticalGains())
        self.on_flight_control(FlightControl(self.design, self.opt.controller, self.opt.limits, vertical=vertical,
                                             hover_thrust=hover))
        self.say(f"hover thrust {hover:.3f}, controller {self.opt.controller}")
