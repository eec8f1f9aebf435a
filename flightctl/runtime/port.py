"""What a service beside the flight (the MQTT side) may see and ask of it: the narrow interface.

A service never reaches into the runtime's parts. It reads a :class:`FlightSnapshot` (plain
values, copied once per call) and makes requests that the flight takes at its own pace: a new
control law at the next mission tick, a checked live command for the live targets, an abort
for the supervisor. :class:`FlightPort` is that interface; the runtime builds one over itself
(:meth:`flightctl.runtime.app.FlightApp.port`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

HOVER_SPEED_MPS = 0.3  # "hovering": the target is zero and the vehicle this calm


@dataclass(frozen=True)
class FlightSnapshot:
    """The flight right now, as a service may show it (SI units; None: not known yet)."""

    t_s: float  # mission/state time (the vehicle's clock when pacing on it)
    state: str  # the supervisor's flight state (flightctl.runtime.supervisor.State values)
    mode: str  # the vehicle's PX4 mode
    armed: bool
    engage: str  # pilot | auto
    controller: str  # the control law flying (or to fly)
    vn_mps: float | None
    ve_mps: float | None
    z_m: float | None  # NED down, local frame
    target_vn_mps: float | None  # the tick's target, once the control loop has one
    target_ve_mps: float | None
    tilt_rad: float | None
    hovering: bool  # the target is zero and the vehicle calm
    offset_ne_m: tuple[float, float] | None  # from where flightctl took control (None before)
    loop_ticks: int
    loop_overruns: int
    lateness_p99_ms: float | None  # over the last ~10 s of ticks


class FlightPort(Protocol):
    def snapshot(self) -> FlightSnapshot:
        """The flight now (cheap: a few attribute reads)."""

    def request_controller(self, name: str) -> None:
        """Switch the control law at the next mission tick (bumpless; already checked)."""

    def apply_command(self, cmd) -> None:
        """An accepted live command (:class:`flightctl.service.commands.Command`) takes effect."""

    def say(self, text: str) -> None:
        """A line for the operator's console/log."""


def tilt_of(roll_rad: float, pitch_rad: float) -> float:
    return math.hypot(roll_rad, pitch_rad)
