"""Who decides that flightctl flies: the pilot (``--engage pilot``) or flightctl (``auto``).

Pure: what the vehicle's heartbeat and EXTENDED_SYS_STATE say in, a decision out. The
supervisor asks; nothing here sends or waits.

* ``pilot``: the companion-computer convention of MAVROS and MAVSDK offboard scripts. flightctl
  streams setpoints the vehicle can take without a jolt, and flies only once the pilot (RC
  switch) or a ground station *selects* OFFBOARD: a change into OFFBOARD seen while flightctl
  waits. A vehicle already in OFFBOARD when flightctl starts (another offboard program, or a
  selection made before a restart) is not a selection; nor is OFFBOARD on a vehicle disarmed or
  on the ground. After a take-over the pilot must select OFFBOARD again.
* ``auto``: flightctl arms, takes off and switches to OFFBOARD itself, but only when asked to
  take off (``--takeoff``) or on a vehicle that is armed and airborne already; otherwise it
  flies nothing and touches neither the mode nor the arming. A take-off that the autopilot
  or the pilot takes over (:class:`TakeoffWatch`) is theirs: flightctl ends without OFFBOARD.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

ENGAGE_MODES = ("pilot", "auto")


class Vehicle(enum.Enum):
    """What the vehicle is ready for, as far as taking control goes."""

    UNKNOWN = "unknown"  # no heartbeat or no landed state yet
    DISARMED = "disarmed"
    ON_GROUND = "on the ground"  # armed, landed
    AIRBORNE = "airborne"  # armed, in the air


def vehicle_readiness(armed: bool | None, airborne: bool | None) -> Vehicle:
    if armed is None or airborne is None:
        return Vehicle.UNKNOWN
    if not armed:
        return Vehicle.DISARMED
    return Vehicle.AIRBORNE if airborne else Vehicle.ON_GROUND


def auto_refusal(readiness: Vehicle, takeoff: bool, mode: str) -> str | None:
    """Why ``--engage auto`` must not take this vehicle (None: it may)."""
    if mode == "OFFBOARD":
        return ("the vehicle is already in OFFBOARD (another offboard controller is flying it): "
                "flightctl does not take it over")
    if takeoff:
        if readiness is Vehicle.UNKNOWN:
            return "the vehicle's landed state is unknown (no EXTENDED_SYS_STATE): not taking off"
        return None
    if readiness is Vehicle.AIRBORNE:
        return None
    return (f"the vehicle is {readiness.value}: --engage auto takes OFFBOARD only with --takeoff or on an armed, "
            "airborne vehicle (--engage pilot waits for the pilot to select OFFBOARD)")


@dataclass(frozen=True)
class Decision:
    engage: bool
    stream: bool  # stream setpoints at all (not while another program's OFFBOARD flies the vehicle)
    idle: bool  # stream the idle setpoint (disarmed or landed), not the bumpless hover one
    note: str | None  # a change worth telling the operator, once


class PilotEngagement:
    """The pilot's selection of OFFBOARD, from the mode flightctl sees each tick.

    ``update(mode, readiness)`` -> :class:`Decision`. A selection is an edge into OFFBOARD after
    flightctl saw the vehicle in another mode; it engages only on an armed, airborne vehicle.
    Notes come once per change of what flightctl waits for.
    """

    def __init__(self):
        self._seen_other_mode = False
        self._last_note: str | None = None

    def rearm(self) -> None:
        """After a take-over: only a new selection engages again."""
        self._seen_other_mode = False

    def update(self, mode: str, readiness: Vehicle) -> Decision:
        idle = readiness is not Vehicle.AIRBORNE
        if mode != "OFFBOARD":
            self._seen_other_mode = self._seen_other_mode or bool(mode)
            if readiness is Vehicle.AIRBORNE:
                note = f"waiting for the pilot to select OFFBOARD (vehicle in {mode or 'an unknown mode'}, airborne)"
            else:
                note = f"the vehicle is {readiness.value}: streaming an idle setpoint until it is armed and airborne"
            return Decision(False, bool(mode), idle, self._once(note))
        if not self._seen_other_mode:
            # someone else streams the setpoints this OFFBOARD flies on: stay out of their way
            return Decision(False, False, idle, self._once(
                "the vehicle was in OFFBOARD before flightctl started (another offboard program?): silent until "
                "it leaves OFFBOARD and the pilot selects it again"))
        if readiness is not Vehicle.AIRBORNE:
            return Decision(False, True, True, self._once(
                f"OFFBOARD selected, but the vehicle is {readiness.value}: idle until it is armed and airborne "
                "(take off in another mode, then select OFFBOARD)"))
        return Decision(True, True, False, self._once("OFFBOARD selected by the pilot: flying"))

    def _once(self, note: str) -> str | None:
        if note == self._last_note:
            return None
        self._last_note = note
        return note


# PX4 climbs in AUTO.TAKEOFF and ends the take-off in AUTO.LOITER (Hold)
TAKEOFF_MODES = ("AUTO.TAKEOFF", "AUTO.LOITER")
# PX4's heartbeat is 1 Hz: one built before the take-off was accepted may arrive after the ACK
STALE_HEARTBEAT_S = 2.5


class TakeoffWatch:
    """Whether a take-off flightctl commanded is still flightctl's to take over.

    ``reason(mode, armed, now_s)``: None while the vehicle climbs (or holds) armed; otherwise why
    it is someone else's now: a failsafe of the autopilot (PX4 lands at once when its sensors
    time out, "Failsafe: blind land"), or the pilot or a ground station selecting another mode.
    Then flightctl takes nothing and commands nothing. For up to :data:`STALE_HEARTBEAT_S` after
    the take-off was accepted (``now_s`` on the same clock), and until the heartbeat first shows
    AUTO.TAKEOFF, the mode of before the take-off is not a change.
    """

    def __init__(self, mode_before: str, accepted_s: float):
        self.mode_before = mode_before
        self.accepted_s = accepted_s
        self._seen_takeoff = False

    def reason(self, mode: str, armed: bool, now_s: float) -> str | None:
        if not armed:
            return "the vehicle disarmed during the take-off"
        if mode == "AUTO.TAKEOFF":
            self._seen_takeoff = True
        if mode in TAKEOFF_MODES:
            return None
        if mode == self.mode_before and not self._seen_takeoff and now_s - self.accepted_s < STALE_HEARTBEAT_S:
            return None
        return f"the vehicle left the take-off for {mode or 'an unknown mode'} (a failsafe, the pilot or a ground station)"
