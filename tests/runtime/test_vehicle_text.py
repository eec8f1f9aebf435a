"""The autopilot's STATUSTEXT in flightctl's log: levels by MAV_SEVERITY, hostile text made
printable, a flood cut to a burst a second with a count (flightctl/runtime/vehicle_text.py)."""

from __future__ import annotations

import logging

from flightctl.mavlink.codec import MAV, StatusText
from flightctl.runtime.vehicle_text import BURST, VehicleMessages, printable, severity_level


def test_levels_follow_the_mavlink_severity():
    assert severity_level(MAV.MAV_SEVERITY_EMERGENCY) == logging.ERROR
    assert severity_level(MAV.MAV_SEVERITY_CRITICAL) == logging.ERROR
    assert severity_level(MAV.MAV_SEVERITY_ERROR) == logging.ERROR
    assert severity_level(MAV.MAV_SEVERITY_WARNING) == logging.WARNING
    assert severity_level(MAV.MAV_SEVERITY_NOTICE) == logging.INFO
    assert severity_level(MAV.MAV_SEVERITY_INFO) == logging.INFO
    assert severity_level(MAV.MAV_SEVERITY_DEBUG) == logging.DEBUG
    assert severity_level(200) == logging.INFO  # unknown: shown, not hidden


def test_text_is_made_printable_and_px4s_event_marker_dropped():
    assert printable("Failsafe activated: Autoland\t") == "Failsafe activated: Autoland"
    assert printable("ok \x1b[2J\x07 \u00e9") == "ok \\x1b[2J\\x07 \u00e9"
    assert printable("two\nlines\r") == "two\\nlines\\r"


def test_each_message_is_said_at_its_level_and_a_flood_is_cut_with_a_count():
    said = []
    v = VehicleMessages(lambda text, level: said.append((text, level)))
    v.on_text(StatusText(MAV.MAV_SEVERITY_CRITICAL, "Failsafe: blind land\t"), 10.0)
    assert said == [("vehicle: Failsafe: blind land", logging.ERROR)]
    for k in range(3 * BURST):  # within the same second
        v.on_text(StatusText(MAV.MAV_SEVERITY_INFO, f"spam {k}"), 10.1 + k * 0.01)
    assert len(said) == BURST and v.left_out == 2 * BURST + 1
    v.on_text(StatusText(MAV.MAV_SEVERITY_WARNING, "Takeoff denied"), 11.0)  # the next second
    assert said[-2:] == [(f"vehicle: {2 * BURST + 1} more messages not shown", logging.WARNING),
                         ("vehicle: Takeoff denied", logging.WARNING)]
    assert v.said == BURST + 1
