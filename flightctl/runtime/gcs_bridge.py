"""A ground station beside flightctl (``fly --gcs URL``): it may change the mode, not steer.

Everything the vehicle sends is forwarded verbatim to the ground station, as mavlink-router
would: QGroundControl sees the vehicle (and flightctl's heartbeat as its companion). From the
ground station only what a ground station sends to run a vehicle is forwarded (its heartbeat,
commands, parameters, missions, logs, file transfer, manual control, RTK corrections, time):
so a pilot at the ground station can always switch the mode, and a mode change ends
flightctl's flight at once. Setpoints (SET_ATTITUDE_TARGET, SET_POSITION_TARGET_*) are dropped
while flightctl streams its own (two setpoint streams would fight over the vehicle) and
forwarded otherwise; anything else is dropped. Every drop is counted by message type.
"""

from __future__ import annotations

from collections import Counter
from typing import Callable

FORWARDED = frozenset({
    "HEARTBEAT", "MANUAL_CONTROL", "FILE_TRANSFER_PROTOCOL", "SET_MODE",
    "GPS_RTCM_DATA", "GPS_INJECT_DATA",  # RTK corrections from the ground station's base
    "TIMESYNC", "SYSTEM_TIME", "PING",
})
FORWARDED_PREFIXES = ("COMMAND_", "PARAM_", "MISSION_", "LOG_")
SETPOINTS = frozenset({"SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT"})


def forwards(msg_type: str, flightctl_commands: bool) -> bool:
    """Whether a message of this type from the ground station goes on to the vehicle."""
    if msg_type in SETPOINTS:
        return not flightctl_commands
    return msg_type in FORWARDED or msg_type.startswith(FORWARDED_PREFIXES)


class GcsBridge:
    """``to_vehicle(raw)``: forward a frame to the vehicle; ``commanding()``: flightctl streams
    setpoints now."""

    def __init__(self, to_vehicle: Callable[[bytes], object], commanding: Callable[[], bool]):
        self.to_vehicle = to_vehicle
        self.commanding = commanding
        self.forwarded = 0
        self.dropped: Counter = Counter()  # message type -> frames dropped

    def from_gcs(self, msg, arrival_s: float) -> None:
        kind = msg.get_type()
        if forwards(kind, self.commanding()):
            self.forwarded += 1
            self.to_vehicle(msg.get_msgbuf())
        else:
            self.dropped[kind] += 1

    @property
    def stats(self) -> dict:
        return {"forwarded": self.forwarded, "dropped": dict(self.dropped),
                "dropped_setpoints": sum(n for k, n in self.dropped.items() if k in SETPOINTS)}
