"""The autopilot's own messages (STATUSTEXT) in flightctl's event log, as a ground station shows them.

PX4 says why it refused or took over ("Failsafe activated: ...", "Arming denied: ...") in
STATUSTEXT; a pilot reads them in QGroundControl, an operator of flightctl in its log
(``vehicle: <text>``), at the level of their MAV_SEVERITY. They come from the vehicle, so they
are treated as input: unprintable characters are escaped, and a vehicle that floods the link
is cut to :data:`BURST` messages per :data:`WINDOW_S` of wall time, with a count of what was
left out (the flight's tlog, when kept, has every one). A text longer than one message comes
in chunks (``chunk_seq``), each said as it comes.

PX4 (v1.17) sends STATUSTEXT only on a link it has heard a ground station's HEARTBEAT on: on its
onboard link flightctl, an onboard controller, hears them only when a ground station shares the
link (through mavlink-router, say). flightctl never poses as a ground station for them: PX4 would
then take flightctl for its ground link and not see the real one lost.
"""

from __future__ import annotations

import logging
from typing import Callable

from flightctl.mavlink.codec import MAV, StatusText

BURST = 10  # messages said per window; PX4 itself rate-limits its mavlink_log to a few per second
WINDOW_S = 1.0


def severity_level(severity: int) -> int:
    """MAV_SEVERITY (0 EMERGENCY .. 7 DEBUG) -> a ``logging`` level."""
    if severity <= MAV.MAV_SEVERITY_ERROR:
        return logging.ERROR
    if severity == MAV.MAV_SEVERITY_WARNING:
        return logging.WARNING
    if severity == MAV.MAV_SEVERITY_DEBUG:
        return logging.DEBUG
    return logging.INFO  # NOTICE, INFO (and anything unknown: shown, not hidden)


def printable(text: str) -> str:
    """``text`` with control characters escaped. PX4 ends a message that also has an EVENT with a
    tab (so that an events-aware ground station can skip it): that marker is dropped."""
    text = text.rstrip("\t")
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class VehicleMessages:
    """``on_text(value, arrival_s)`` for a :class:`~flightctl.mavlink.telemetry.TelemetryReader`:
    says each of the vehicle's messages through ``say(text, level)``."""

    def __init__(self, say: Callable[[str, int], None]):
        self.say = say
        self.said = 0
        self.left_out = 0
        self._window_start_s = float("-inf")
        self._in_window = 0
        self._left_out_in_window = 0

    def on_text(self, value: StatusText, arrival_s: float) -> None:
        if arrival_s - self._window_start_s >= WINDOW_S:
            if self._left_out_in_window:
                self.say(f"vehicle: {self._left_out_in_window} more messages not shown",
                         logging.WARNING)
            self._window_start_s, self._in_window, self._left_out_in_window = arrival_s, 0, 0
        if self._in_window >= BURST:
            self._left_out_in_window += 1
            self.left_out += 1
            return
        self._in_window += 1
        self.said += 1
        self.say(f"vehicle: {printable(value.text)}", severity_level(value.severity))
