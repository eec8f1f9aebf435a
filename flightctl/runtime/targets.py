"""Where the velocity target comes from, behind one interface (:class:`TargetSource`).

A mission file and ``--velocity VN,VE`` (a one-segment mission) are :class:`MissionTargets`;
live commands (MQTT) are another source with the same three calls. The control loop asks
``target(now, position)`` every tick and ``finished(now)`` to end the flight; nothing else.
"""

from __future__ import annotations

from typing import Protocol

from flightctl.mission import Mission


class TargetSource(Protocol):
    name: str

    def start(self, now_s: float, position_ne_m: tuple[float, float]) -> None:
        """The vehicle is ours from now on, here (north, east in the vehicle's local frame)."""

    def target(self, now_s: float, position_ne_m: tuple[float, float]) -> tuple[float, float]:
        """The NED (north, east) velocity target in m/s for this tick."""

    def finished(self, now_s: float) -> bool:
        """True once the flight has nothing more to fly."""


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

    def finished(self, now_s: float) -> bool:
        return self._t0_s is not None and now_s - self._t0_s >= self.duration_s

    def describe(self) -> str:
        return f"mission {self.name!r} ({self.duration_s:g} s)"
