"""Where the velocity target comes from, behind one interface (:class:`TargetSource`).

A mission file and ``--velocity VN,VE`` (a one-segment mission) are :class:`MissionTargets`;
live commands (MQTT, docs/mqtt.md) are :class:`LiveTargets`. The control loop asks
``target(now, position)`` every tick and the supervisor ``finished(now)``, which says whether
and how the flight ends; nothing else.
"""

from __future__ import annotations

from typing import Protocol

from flightctl.exits import Exit, ExitStatus
from flightctl.mission import Mission


class TargetSource(Protocol):
    name: str

    def start(self, now_s: float, position_ne_m: tuple[float, float]) -> None:
        """The vehicle is ours from now on, here (north, east in the vehicle's local frame)."""

    def target(self, now_s: float, position_ne_m: tuple[float, float]) -> tuple[float, float]:
        """The NED (north, east) velocity target in m/s for this tick."""

    def attitude(self, now_s: float) -> tuple[float, float] | None:
        """An open-loop (forward, right) tilt to fly instead of the velocity law (rad), or None."""

    def finished(self, now_s: float) -> Exit | None:
        """How the flight ends, once it has nothing more to fly; None until then."""

    def describe(self) -> str:
        """A few words for the console."""


class MissionTargets:
    """A mission's timed segments, from where and when it started (position segments are relative)."""

    def __init__(self, mission: Mission):
        self.mission = mission
        self.name = mission.name
        self.duration_s = mission.duration_s
        self._t0_s: float | None = None
        self._origin = (0.0, 0.0)

    def start(self, now_s: float, position_ne_m: tuple[float, float]) -> None:
        self._t0_s, self._origin = now_s, position_ne_m

    def target(self, now_s: float, position_ne_m: tuple[float, float]) -> tuple[float, float]:
        if self._t0_s is None:
            return 0.0, 0.0
        rel = (position_ne_m[0] - self._origin[0], position_ne_m[1] - self._origin[1])
        return self.mission.target(now_s - self._t0_s, rel)

    def attitude(self, now_s: float) -> tuple[float, float] | None:
        return None if self._t0_s is None else self.mission.attitude_target(now_s - self._t0_s)

    def finished(self, now_s: float) -> Exit | None:
        done = self._t0_s is not None and now_s - self._t0_s >= self.duration_s
        return Exit(ExitStatus.MISSION_COMPLETE) if done else None

    def describe(self) -> str:
        return f"mission {self.name!r} ({self.duration_s:g} s)"


class LiveTargets:
    """Targets from live commands (:class:`flightctl.service.commands.Command`), hovering between them.

    A velocity holds for its ``hold_s`` and then decays to hover unless renewed: a dead planner
    never leaves a zombie target, as PX4's offboard timeout protects against a dead companion.
    A mission flies from where the vehicle is when it arrives, then hovers. ``land`` and
    ``abort`` end the flight. With ``initial``, that mission flies first and ends the flight
    when it completes, unless a command took over before.
    """

    def __init__(self, initial: MissionTargets | None = None):
        self.name = initial.name if initial else "live"
        self._initial = initial
        self._mission: MissionTargets | None = initial
        self._velocity = (0.0, 0.0)
        self._velocity_until_s = float("-inf")
        self._end: Exit | None = None
        self._position = (0.0, 0.0)
        self.last_command: str = ""

    def start(self, now_s: float, position_ne_m: tuple[float, float]) -> None:
        self._position = position_ne_m
        if self._mission is not None:
            self._mission.start(now_s, position_ne_m)

    def apply(self, cmd, now_s: float) -> None:
        """An accepted command takes effect now (already checked: schema, envelope, state, auth)."""
        self.last_command = cmd.command
        if cmd.command not in ("land", "abort", "controller"):
            self._initial = None  # a live command took over: the flight no longer ends with the file's mission
            self._mission = None
            self._velocity_until_s = float("-inf")
        if cmd.command == "velocity":
            self._velocity, self._velocity_until_s = (cmd.vn_mps, cmd.ve_mps), now_s + cmd.hold_s
        elif cmd.command == "mission":
            self._mission = MissionTargets(cmd.mission)
            self._mission.start(now_s, self._position)
        elif cmd.command == "land":
            self._end = Exit(ExitStatus.LAND_COMMANDED)
        elif cmd.command == "abort":
            self._end = Exit(ExitStatus.ABORT_COMMANDED)

    def target(self, now_s: float, position_ne_m: tuple[float, float]) -> tuple[float, float]:
        self._position = position_ne_m
        if self._mission is not None:
            if self._mission.finished(now_s) is None:
                return self._mission.target(now_s, position_ne_m)
            self._mission = None  # done: hover here
        if now_s <= self._velocity_until_s:
            return self._velocity
        return 0.0, 0.0

    def attitude(self, now_s: float) -> tuple[float, float] | None:
        return self._mission.attitude(now_s) if self._mission is not None else None

    def finished(self, now_s: float) -> Exit | None:
        if self._end is not None:
            return self._end
        if self._initial is not None:
            return self._initial.finished(now_s)
        return None

    def hovering_target(self, now_s: float) -> bool:
        """No velocity or mission under way (the target is zero)."""
        return self._mission is None and now_s > self._velocity_until_s

    def describe(self) -> str:
        return self._initial.describe() + " (live commands)" if self._initial else "live commands (hovering)"
