"""The schema check of a live command: which commands exist, their fields, types and ranges.

:func:`parse_command` checks, in order: the ``id`` (a string of 1-64 characters or a 64-bit
integer), the ``command`` (one of :data:`COMMANDS`), no field the command does not take, then
each field's type and range (finite numbers, never booleans; ``hold_s`` in :data:`HOLD_RANGE_S`;
a built-in mission by name, or an inline one validated as a mission file is). Every failure
raises ``_Refused`` in category ``schema``; the result is a :class:`Command`.

:func:`strip_vehicle_id` is the unauthenticated form of the vehicle check: a plain command may
name its vehicle, and is refused when it names another.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from types import MappingProxyType
from typing import Any, Callable, Mapping

from flightctl.builtin_missions import NAMES as BUILTIN_MISSIONS
from flightctl.builtin_missions import builtin_path
from flightctl.control.base import CONTROLLERS
from flightctl.mission import Mission, MissionError, load_mission, mission_from_dict
from flightctl.service.refusal import _Refused, fmt, json_type, show

COMMANDS = ("velocity", "hold", "land", "mission", "abort", "controller")
COMMON_FIELDS = ("id", "command")
FIELDS: Mapping[str, tuple[str, ...]] = MappingProxyType({
    "velocity": ("vn_mps", "ve_mps", "hold_s"),
    "hold": (),
    "land": (),
    "mission": ("name", "mission"),
    "abort": (),
    "controller": ("controller",),
})
INLINE_MISSION_FIELDS = ("name", "segment")

MAX_ID_CHARS = 64
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
HOLD_RANGE_S = (0.1, 10.0)
DEFAULT_HOLD_S = 1.0


@dataclass(frozen=True)
class Command:
    """An accepted command: every field checked, ready for the flight."""

    id: str | int
    command: str
    vn_mps: float = 0.0
    ve_mps: float = 0.0
    hold_s: float = DEFAULT_HOLD_S
    mission: Mission | None = None
    controller: str | None = None


@cache
def builtin_missions() -> Mapping[str, Mission]:
    """The shipped missions, read once (so a check does no file I/O)."""
    return MappingProxyType({name: load_mission(builtin_path(name)) for name in BUILTIN_MISSIONS})


def usable_id(obj: dict[str, Any]) -> str | int | None:
    """The payload's id if it is a valid one (for the ack), else None."""
    value = obj.get("id")
    if isinstance(value, str) and 1 <= len(value) <= MAX_ID_CHARS:
        return value
    if isinstance(value, int) and not isinstance(value, bool) and INT64_MIN <= value <= INT64_MAX:
        return value
    return None


def known_command(obj: dict[str, Any]) -> str | None:
    value = obj.get("command")
    return value if isinstance(value, str) and value in COMMANDS else None


def strip_vehicle_id(obj: dict[str, Any], vehicle_id: str | None) -> dict[str, Any]:
    """An unauthenticated command without its optional ``vehicle_id``, which must be this vehicle's."""
    if "vehicle_id" not in obj:
        return obj
    got = obj["vehicle_id"]
    if vehicle_id is None:
        raise _Refused("schema", f"vehicle_id {show(got)} cannot be checked: this checker has no vehicle id")
    if got != vehicle_id:
        raise _Refused("schema", f"vehicle_id {show(got)} is not this vehicle's {show(vehicle_id)}")
    return {k: v for k, v in obj.items() if k != "vehicle_id"}


def _require_id(obj: dict[str, Any]) -> str | int:
    ident = usable_id(obj)
    if ident is not None:
        return ident
    rule = f"a string of 1-{MAX_ID_CHARS} characters or a 64-bit integer"
    if "id" not in obj:
        raise _Refused("schema", f"id is missing ({rule})")
    value = obj["id"]
    if isinstance(value, str):
        raise _Refused("schema", f"id is {len(value)} characters long ({rule})")
    if isinstance(value, int) and not isinstance(value, bool):
        raise _Refused("schema", f"id {show(value)} is outside the 64-bit integer range")
    raise _Refused("schema", f"id must be {rule} (got {show(value)})")


def _number(obj: dict[str, Any], command: str, field: str, default: float | None = None) -> float:
    """A finite int or float (not a bool: ``true`` is a typo, not 1)."""
    if field not in obj:
        if default is not None:
            return default
        raise _Refused("schema", f"{command}: {field} is missing (a number)")
    value = obj[field]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise _Refused("schema", f"{command}: {field} must be a finite number (got {show(value)})")
    return float(value)


def _parse_velocity(ident: str | int, obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    vn_mps = _number(obj, "velocity", "vn_mps")
    ve_mps = _number(obj, "velocity", "ve_mps")
    hold_s = _number(obj, "velocity", "hold_s", DEFAULT_HOLD_S)
    lo, hi = HOLD_RANGE_S
    if not lo <= hold_s <= hi:
        raise _Refused("schema", f"velocity: hold_s must be in [{lo:g}, {hi:g}] s (got {fmt(hold_s)})")
    return Command(ident, "velocity", vn_mps=vn_mps, ve_mps=ve_mps, hold_s=hold_s)


def _inline_mission(doc: Any) -> Mission:
    """An inline mission, the TOML file's table as JSON, validated as a mission file is."""
    if not isinstance(doc, dict):
        raise _Refused("schema", "mission: mission must be an object {\"name\", \"segment\"} "
                                 f"(got {json_type(doc)})")
    extra = sorted(k for k in doc if k not in INLINE_MISSION_FIELDS)
    if extra:
        raise _Refused("schema", f"mission: unknown field {show(extra[0])} in the inline mission "
                                 "(it takes name, segment)")
    try:
        return mission_from_dict(doc, "mission")
    except MissionError as exc:
        raise _Refused("schema", str(exc)) from None
    except (TypeError, ValueError, OverflowError) as exc:  # what mission_from_dict does not foresee
        raise _Refused("schema", f"mission: not a valid mission ({exc.__class__.__name__})") from None


def _parse_mission(ident: str | int, obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    has_name, has_inline = "name" in obj, "mission" in obj
    names = ", ".join(sorted(builtins))
    if has_name == has_inline:
        which = "both" if has_name else "neither"
        raise _Refused("schema", f"mission: give exactly one of name (a built-in: {names}) "
                                 f"or mission (inline); got {which}")
    if has_inline:
        return Command(ident, "mission", mission=_inline_mission(obj["mission"]))
    name = obj["name"]
    if not isinstance(name, str) or name not in builtins:
        raise _Refused("schema", f"mission: name must be a built-in mission, one of {names} (got {show(name)})")
    return Command(ident, "mission", mission=builtins[name])


def _parse_controller(ident: str | int, obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    choices = ", ".join(CONTROLLERS)
    if "controller" not in obj:
        raise _Refused("schema", f"controller: controller is missing (one of {choices})")
    name = obj["controller"]
    if not isinstance(name, str) or name not in CONTROLLERS:
        raise _Refused("schema", f"controller: controller must be one of {choices} (got {show(name)})")
    return Command(ident, "controller", controller=name)


def _parse_plain(ident: str | int, obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    return Command(ident, obj["command"])


_PARSERS: Mapping[str, Callable[[str | int, dict[str, Any], Mapping[str, Mission]], Command]] = MappingProxyType({
    "velocity": _parse_velocity,
    "hold": _parse_plain,
    "land": _parse_plain,
    "mission": _parse_mission,
    "abort": _parse_plain,
    "controller": _parse_controller,
})


def parse_command(obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    """The schema check: id, command, no unknown fields, every field's type and range."""
    ident = _require_id(obj)
    if "command" not in obj:
        raise _Refused("schema", f"command is missing (one of {', '.join(COMMANDS)})")
    name = known_command(obj)
    if name is None:
        raise _Refused("schema", f"command {show(obj['command'])} is not one of {', '.join(COMMANDS)}")
    allowed = COMMON_FIELDS + FIELDS[name]
    extra = sorted(k for k in obj if k not in allowed)
    if extra:
        takes = ", ".join(FIELDS[name]) or "no other fields"
        raise _Refused("schema", f"{name}: unknown field {show(extra[0])} (it takes {takes})")
    return _PARSERS[name](ident, obj, builtins)
