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
    CHECK_FAILED = 6  # flights flew, but a check over them failed (soak invariants, a fault run not ending safe)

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
    ExitCode.CHECK_FAILED: "flights flew, but a check over them failed (soak invariants, a fault run not ending safe)",
}


class ExitStatus(enum.Enum):
    """How a flight ended: the exit code, what flightctl did about it, and the reason's wording.

    ``action``: ``land`` (hold, then land if the flight was asked to, ``--land``), ``land-now``
    (hold, then land whatever ``--land`` says), ``level`` (wings level for a moment, then the
    autopilot's hold), ``hold`` (the autopilot's hold), ``release`` (send nothing more: someone
    else flies the vehicle), ``none`` (flightctl never took control).
    """

    MISSION_COMPLETE = (ExitCode.OK, "land", "mission complete")
    STOPPED_BY_SIGNAL = (ExitCode.OK, "land-now", "signal: hold, then land")
    LAND_COMMANDED = (ExitCode.OK, "land-now", "land commanded: hold, then land")
    ABORT_COMMANDED = (ExitCode.OK, "hold", "abort commanded: handed back to the autopilot's hold")
    STALE_TELEMETRY = (ExitCode.FAILSAFE, "level", "telemetry stale: levelled, then handed back to the autopilot's hold")
    POSITION_LOST = (ExitCode.FAILSAFE, "level", "position lost: levelled, then handed back to the autopilot's hold")
    TILT_SATURATED = (ExitCode.FAILSAFE, "hold", "tilt saturated: handed back to the autopilot's hold")
    LEASH = (ExitCode.FAILSAFE, "hold", "outside the leash: handed back to the autopilot's hold")
    VEHICLE_SATURATED = (ExitCode.FAILSAFE, "hold",
                         "the vehicle cannot follow (saturated): handed back to the autopilot's hold")
    DIVERGING = (ExitCode.FAILSAFE, "hold",
                 "velocity estimate diverging from the measurement: handed back to the autopilot's hold")
    TAKEN_OVER = (ExitCode.TAKEN_OVER, "release", "mode taken away: stopped commanding")
    NOT_FLOWN = (ExitCode.NOT_FLOWN, "none", "the vehicle was not flown")
    INTERNAL_ERROR = (ExitCode.INTERNAL_ERROR, "hold", "internal error: handed back to the autopilot's hold")

    def __init__(self, code: ExitCode, action: str, reason: str):
        self.code = code
        self.action = action
        self.reason = reason


class Exit:
    """One flight's outcome: a status and, where the rule knows more, the reason in full."""

    __slots__ = ("status", "detail")

    def __init__(self, status: ExitStatus, detail: str = ""):
        self.status = status
        self.detail = detail

    @property
    def code(self) -> ExitCode:
        return self.status.code

    @property
    def reason(self) -> str:
        if not self.detail:
            return self.status.reason
        if self.status.action in ("hold", "level") and "handed back" not in self.detail:
            return f"{self.detail}: handed back to the autopilot's hold"
        return self.detail

    def __repr__(self) -> str:
        return f"Exit({self.status.name}, {self.reason!r})"
