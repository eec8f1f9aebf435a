"""What the vehicle tells us: the latest values, fed only by the codec.

:class:`TelemetryReader` is the link's message callback. Every message goes through
:func:`flightctl.mavlink.codec.decode` (NaN and unusable values never get past it); the reader
keeps only what comes from the vehicle's autopilot (the system and component of the first
autopilot HEARTBEAT, or of ``--target-system``), never an older sample than the one it has, and
only the COMMAND_ACKs addressed to us. Pure bookkeeping: no asyncio, no sockets; pacing hooks
(``on_attitude``, ``on_batch``) tell the control loop's clock that a tick may be due. The log
protocol's replies (LOG_ENTRY, LOG_DATA) are a stream, not latest values: they go to the
``on_log`` hook (the log client, :mod:`flightctl.mavlink.logs`), never into :class:`Telemetry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from flightctl.mavlink import codec
from flightctl.mavlink.codec import MAV


@dataclass
class Telemetry:
    """Latest values from the vehicle; written only by :class:`TelemetryReader`."""

    system_id: int | None = None  # the vehicle's autopilot: system and component of its HEARTBEAT
    component_id: int | None = None
    heartbeat: codec.Heartbeat | None = None
    heartbeat_wall_s: float = -math.inf
    heartbeats: int = 0  # from the vehicle's autopilot
    attitude: codec.Attitude | None = None
    attitude_wall_s: float = -math.inf
    position: codec.LocalPosition | None = None
    position_wall_s: float = -math.inf
    gps: codec.GpsVelocity | None = None
    gps_wall_s: float = -math.inf
    landed_state: int = MAV.MAV_LANDED_STATE_UNDEFINED
    autopilot_target: codec.AutopilotTarget | None = None  # what its attitude loop tracks (ATTITUDE_TARGET)
    autopilot_target_wall_s: float = -math.inf
    vehicle_time_s: float = 0.0
    out_of_order: int = 0
    acks: dict = field(default_factory=dict)  # command -> MAV_RESULT, acks addressed to us only
    statustext: list = field(default_factory=list)
    params: dict = field(default_factory=dict)

    @property
    def airborne(self) -> bool:
        return codec.LandedState(self.landed_state).airborne

    @property
    def landed_state_known(self) -> bool:
        return self.landed_state != MAV.MAV_LANDED_STATE_UNDEFINED

    @property
    def armed(self) -> bool | None:
        return None if self.heartbeat is None else self.heartbeat.armed

    @property
    def autopilot_thrust(self) -> float | None:
        """The autopilot's own collective (its hover thrust while it holds)."""
        return None if self.autopilot_target is None else self.autopilot_target.thrust_norm


class TelemetryReader:
    """``on_message(msg, arrival_s)`` for a :class:`~flightctl.mavlink.link.MavlinkLink`.

    ``us()``: our (system, component), for the acks; ``target_system``: the vehicle to follow
    (None: the first autopilot heard); ``on_vehicle(system_id)``: called once it is found;
    ``on_log(value, arrival_s)``: each :class:`~flightctl.mavlink.codec.LogEntry` and
    :class:`~flightctl.mavlink.codec.LogData` from the vehicle's autopilot (settable later: a log
    client attaches itself to a running reader); ``on_text(value, arrival_s)``: each
    :class:`~flightctl.mavlink.codec.StatusText` of the vehicle's autopilot.
    """

    def __init__(self, tm: Telemetry, us: Callable[[], tuple[int, int]], target_system: int | None = None,
                 on_vehicle: Callable[[int], None] | None = None,
                 on_attitude: Callable[[float, float], None] | None = None,
                 on_batch: Callable[[float, float], None] | None = None,
                 on_log: Callable[[object, float], None] | None = None,
                 on_timesync: Callable[[int, float], None] | None = None,
                 on_text: Callable[[codec.StatusText, float], None] | None = None):
        self.tm = tm
        self.us = us
        self.target_system = target_system
        self.on_vehicle = on_vehicle
        self.on_attitude = on_attitude  # (time_boot_s, arrival_s): a new ATTITUDE sample
        self.on_batch = on_batch  # (time_boot_s, arrival_s): SYSTEM_TIME (a lockstep batch ends)
        self.on_log = on_log  # (LogEntry | LogData, arrival_s): the log protocol's replies
        self.on_timesync = on_timesync  # (ts1_ns, arrival_s): an answer to a TIMESYNC request (the round trip)
        self.on_text = on_text  # (StatusText, arrival_s): the autopilot's own message to its operator

    def on_message(self, msg, arrival_s: float) -> None:
        tm = self.tm
        value = codec.decode(msg)
        if value is None:
            return
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if isinstance(value, codec.Heartbeat):
            if tm.system_id is None and self.target_system in (None, value.system_id):
                tm.system_id, tm.component_id = source
                if self.on_vehicle is not None:
                    self.on_vehicle(value.system_id)
            if source == (tm.system_id, tm.component_id):
                tm.heartbeat, tm.heartbeat_wall_s = value, arrival_s
                tm.heartbeats += 1
            return
        if tm.system_id is None or source != (tm.system_id, tm.component_id):
            return  # before the vehicle, another vehicle, or another component of ours (a camera)
        t_boot = getattr(msg, "time_boot_ms", None)
        if t_boot is not None:
            tm.vehicle_time_s = max(tm.vehicle_time_s, t_boot / 1000.0)
        handler = _HANDLERS.get(type(value))
        if handler is not None:
            handler(self, value, arrival_s)

    # -- one handler per typed value -------------------------------------------------------
    def _attitude(self, value: codec.Attitude, arrival_s: float) -> None:
        tm = self.tm
        if tm.attitude and value.time_boot_s < tm.attitude.time_boot_s:
            tm.out_of_order += 1  # an old datagram overtaken on the way: never use it
            return
        tm.attitude, tm.attitude_wall_s = value, arrival_s
        if self.on_attitude is not None:
            self.on_attitude(value.time_boot_s, arrival_s)

    def _position(self, value: codec.LocalPosition, arrival_s: float) -> None:
        tm = self.tm
        if tm.position and value.time_boot_s < tm.position.time_boot_s:
            tm.out_of_order += 1
            return
        tm.position, tm.position_wall_s = value, arrival_s

    def _gps(self, value: codec.GpsVelocity, arrival_s: float) -> None:
        self.tm.gps, self.tm.gps_wall_s = value, arrival_s

    def _system_time(self, value: codec.SystemTime, arrival_s: float) -> None:
        if self.on_batch is not None:
            self.on_batch(value.time_boot_s, arrival_s)

    def _target(self, value: codec.AutopilotTarget, arrival_s: float) -> None:
        self.tm.autopilot_target, self.tm.autopilot_target_wall_s = value, arrival_s

    def _landed(self, value: codec.LandedState, arrival_s: float) -> None:
        self.tm.landed_state = value.landed_state

    def _ack(self, value: codec.CommandAck, arrival_s: float) -> None:
        system, component = self.us()
        # MAVLink 2 acks name the commander: a ground station's ack on a shared link is not ours
        if value.target_system in (0, system) and value.target_component in (0, component):
            self.tm.acks[value.command] = value.result

    def _text(self, value: codec.StatusText, arrival_s: float) -> None:
        self.tm.statustext.append(value.text)
        del self.tm.statustext[:-20]
        if self.on_text is not None:
            self.on_text(value, arrival_s)

    def _param(self, value: codec.ParamValue, arrival_s: float) -> None:
        self.tm.params[value.name] = value.value

    def _timesync(self, value: codec.TimesyncAnswer, arrival_s: float) -> None:
        if self.on_timesync is not None:
            self.on_timesync(value.ts1_ns, arrival_s)

    def _log(self, value, arrival_s: float) -> None:
        if self.on_log is not None:
            self.on_log(value, arrival_s)


_HANDLERS = {
    codec.Attitude: TelemetryReader._attitude,
    codec.LocalPosition: TelemetryReader._position,
    codec.GpsVelocity: TelemetryReader._gps,
    codec.SystemTime: TelemetryReader._system_time,
    codec.AutopilotTarget: TelemetryReader._target,
    codec.LandedState: TelemetryReader._landed,
    codec.CommandAck: TelemetryReader._ack,
    codec.StatusText: TelemetryReader._text,
    codec.ParamValue: TelemetryReader._param,
    codec.LogEntry: TelemetryReader._log,
    codec.LogData: TelemetryReader._log,
    codec.TimesyncAnswer: TelemetryReader._timesync,
}
