"""The exit codes of every ``flightctl`` command: one enum, listed in the README.

A flight's outcome maps onto these (``flightctl fly``, ``mission run``, ``demo``, ``compare``);
commands that fly nothing use OK and USAGE only.
"""

from __future__ import annotations

import enum


class ExitCode(enum.IntEnum):
    OK = 0  # the job is done (a flight: mission complete, or stopped by SIGINT/SIGTERM and landed)
    FAILSAFE = 1  # a failsafe ended the flight (stale telemetry, tilt saturated, estimate diverging): handed back to hold
    USAGE = 2  # bad input (options, gains, mission, URL, log): one line on stderr, nothing flown
    TAKEN_OVER = 3  # the pilot or a ground station changed the mode: flightctl stopped commanding at once
    NOT_FLOWN = 4  # no vehicle, or it refused to arm, take off or enter OFFBOARD: flightctl never took control
    INTERNAL_ERROR = 5  # a crash inside flightctl: the flight was handed back to hold, the record kept

    @property
    def meaning(self) -> str:
        return _MEANING[self]


_MEANING = {
    ExitCode.OK: "done (mission complete, or stopped by a signal and landed)",
    ExitCode.FAILSAFE: "a failsafe ended the flight; the vehicle was handed back to the autopilot's hold",
    ExitCode.USAGE: "bad input: one line on stderr, nothing flown",
    ExitCode.TAKEN_OVER: "the pilot or a ground station took the vehicle; flightctl stopped commanding",
    ExitCode.NOT_FLOWN: "no vehicle, or it refused to arm, take off or enter OFFBOARD",
    ExitCode.INTERNAL_ERROR: "a crash inside flightctl; the flight was handed back to hold and the record kept",
}
