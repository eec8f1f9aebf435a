"""Once the vehicle answers: ask for the streams the loop needs (remembered, to be put back at
exit), read its hover thrust and offboard-loss timeout, check its clock, and wait for its landed
state (engagement needs it)."""

from __future__ import annotations

import asyncio
from typing import Callable

from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV
from flightctl.mavlink.offboard import CommandRefused, Offboard
from flightctl.runtime.flight_control import FlightControl
from flightctl.runtime.vertical import VerticalGains
from flightctl.runtime.streams import UNUSED_STREAMS, StreamRates

# The vertical loop's defaults are soft because RTK velocity arrives ~0.2 s late (VerticalGains).
# A gains file whose velocity has (almost) no lag, like PX4's EKF estimate (t_d_s ~ 0), gets PX4's
# own vertical gains (MPC_Z_P 1, MPC_Z_VEL_P_ACC 4, MPC_Z_VEL_I_ACC 2): on PX4 SIH the soft loop let
# the altitude wander 0.35-0.58 m over 5 m/s steps, these hold it at ~0.42 m (3 of 3 flights).
UNLAGGED_VELOCITY_S = 0.05
UNLAGGED_VERTICAL = VerticalGains(kp_z=1.0, kp_vz=4.0, ki_vz=2.0)
LANDED_STATE_WAIT_S = 2.0  # EXTENDED_SYS_STATE comes at 5 Hz on PX4's onboard link
SETUP_PARAMS = ("MPC_THR_HOVER", "COM_OF_LOSS_T")  # the hover thrust, and the offboard-loss timeout
DEFAULT_OFFBOARD_LOSS_S = 1.0  # PX4's COM_OF_LOSS_T default, until the vehicle says otherwise


def vertical_gains(opt, design) -> VerticalGains:
    return opt.vertical or (UNLAGGED_VERTICAL if design.gains.model.t_d_s < UNLAGGED_VELOCITY_S else VerticalGains())


def flight_control(opt, design) -> FlightControl:
    """The vehicle's flight control, before the vehicle is heard (its hover thrust comes at connect)."""
    return FlightControl(design, opt.controller, opt.limits, vertical=vertical_gains(opt, design),
                         hover_thrust=opt.hover_thrust or 0.5)


class VehicleSetup:
    def __init__(self, opt, design, tm, link, offboard: Offboard, streams: StreamRates, fc: FlightControl,
                 wall: Callable[[], float], say: Callable[[str], None]):
        self.opt = opt
        self.design = design
        self.tm = tm
        self.link = link
        self.offboard = offboard
        self.streams = streams
        self.fc = fc
        self.wall = wall
        self.say = say

    def no_vehicle_text(self) -> str:
        which = f"system {self.opt.target_system}" if self.opt.target_system is not None else "a vehicle"
        error = f" (last link error: {self.link.counters.last_error})" if self.link.counters.last_error else ""
        return f"a HEARTBEAT from {which} on {self.link.endpoint}{error}"

    @property
    def offboard_loss_s(self) -> float:
        """PX4's COM_OF_LOSS_T: how long the vehicle flies the last setpoint after flightctl stops."""
        return float(self.tm.params.get("COM_OF_LOSS_T", DEFAULT_OFFBOARD_LOSS_S))

    async def connected(self, offboard: Offboard, stop: asyncio.Event) -> None:
        target = offboard.target()
        # the streams at the loop rate: PX4 sends LOCAL_POSITION_NED at ~30 Hz on the onboard link;
        # ATTITUDE_TARGET (what the autopilot holds: the bumpless setpoint, its hover thrust) at 10 Hz,
        # at the loop rate when the autopilot's velocity loop flies (the record's setpoint then)
        rate = 1.0 / self.design.dt_s
        for msg_id, hz in ((MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED, rate), (MAV.MAVLINK_MSG_ID_ATTITUDE, rate),
                           (MAV.MAVLINK_MSG_ID_ATTITUDE_TARGET, rate if self.opt.velocity_command else 10.0)):
            self.streams.ask(msg_id, hz)
        if self.opt.trims_streams:
            for msg_id in UNUSED_STREAMS:
                self.streams.ask(msg_id, 0.0)
        for name in SETUP_PARAMS:
            offboard.send(codec.param_request_read(target, name))
        await offboard.wait_for(lambda: self.tm.attitude is not None and self.tm.position is not None,
                                self.opt.connect_timeout_s, "attitude and local position (a valid estimate)", stop)
        if self.opt.clock == "wall":  # (paced on the vehicle's clock, its speed is whatever it is)
            await self._refuse_a_sped_up_vehicle()
        # the landed state (engagement needs it) and the two parameters: a vehicle that never answers
        # a parameter read is flown on the defaults, and says so below
        clock = offboard.flight_clock
        t_end = clock.now() + LANDED_STATE_WAIT_S
        while (not (self.tm.landed_state_known and all(n in self.tm.params for n in SETUP_PARAMS))
               and clock.now() < t_end and not stop.is_set()):
            await clock.pause()
        missing = [n for n in SETUP_PARAMS if n not in self.tm.params]
        if missing:
            self.say(f"no answer for {', '.join(missing)} within {LANDED_STATE_WAIT_S:g} s: flying on the defaults")
        hover = self.opt.hover_thrust or float(self.tm.params.get("MPC_THR_HOVER", 0.5))
        self.fc.set_hover_thrust(hover)
        self.say(f"hover thrust {hover:.3f}, controller {self.opt.controller}, offboard loss after "
                 f"{self.offboard_loss_s:g} s (COM_OF_LOSS_T)")

    async def _refuse_a_sped_up_vehicle(self) -> None:
        wall0, vehicle0 = self.wall(), self.tm.vehicle_time_s
        await asyncio.sleep(0.3)
        speed = (self.tm.vehicle_time_s - vehicle0) / max(self.wall() - wall0, 1e-3)
        if speed > 1.5:
            # PX4 SITL in lockstep with PX4_SIM_SPEED_FACTOR > 1: 50 Hz of wall time would be a
            # fraction of the loop rate on the vehicle, and its timeouts would not be ours
            raise CommandRefused(f"the vehicle's clock runs {speed:.1f}x faster than wall time (a sped-up SITL): "
                                 "use --clock vehicle")
