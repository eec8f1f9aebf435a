"""Fault scenario files (``faults/*.toml``) -> a validated, frozen :class:`Scenario`.

Format (sitl/README.md "Faults", faults/README.md)::

    name = "rtk-dropout-2s"                 # optional (default: the file's stem)
    description = "RTK withheld for 2 s"    # optional
    [[fault]]                               # one or more
    kind = "rtk_dropout"
    start_s = 12.0        # sim s after the vehicle first entered OFFBOARD, >= 0
    duration_s = 2.0      # > 0, or inf (until the end of the run)

Every field is checked for type and range; unknown keys are refused, so a typo cannot fall
back to a default. The first problem raises :class:`FaultFileError` with one line naming the
file, the fault's index (0-based, file order: the ``index`` of the fault log) and the field,
e.g. ``bad.toml: fault[1].fraction: must be <= 1, got 1.5``.

``duration_s`` is required for the transient kinds (link faults, sensor faults, motor_out) so
that a forgotten line cannot make a 2 s dropout permanent; for the one-shot changes
(payload_drop, payload_pickup, gust_front) it may be omitted, meaning ``inf``: the change
stays. A finite duration always means "undone at the end" (the payload comes back, the
picked-up mass is released, the wind returns to what it was).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from ..physics.config import show_key, show_value

LINK_KINDS = ("cut", "loss", "duplicate", "reorder", "latency", "garbage")
SENSOR_KINDS = ("rtk_dropout", "rtk_jump", "attitude_bias", "vibration")
VEHICLE_KINDS = ("motor_out", "payload_drop", "payload_pickup", "gust_front")
KINDS = LINK_KINDS + SENSOR_KINDS + VEHICLE_KINDS
ONE_SHOT_KINDS = ("payload_drop", "payload_pickup", "gust_front")   # duration_s optional
DIRECTIONS = ("both", "up", "down")        # up: client -> vehicle, down: vehicle -> client

_MISSING = object()


class FaultFileError(ValueError):
    """A fault scenario file is missing, unreadable or has an invalid field (one line)."""


@dataclass(frozen=True)
class _Spec:
    kind: type = float           # float, int or str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    default: Any = _MISSING
    choices: tuple = ()


_DIR = _Spec(str, default="both", choices=DIRECTIONS)
_FRACTION = _Spec(float, 0.0, 1.0, lo_open=True)

# kind -> {field: spec} (besides kind, start_s, duration_s)
FIELDS: dict[str, dict[str, _Spec]] = {
    "cut": {"direction": _DIR},
    "loss": {"fraction": _FRACTION, "direction": _DIR},
    "duplicate": {"fraction": _FRACTION, "direction": _DIR},
    "reorder": {"fraction": _FRACTION, "direction": _DIR},
    "latency": {"mean_s": _Spec(float, 0.0, 10.0, lo_open=True),
                "jitter_s": _Spec(float, 0.0, 10.0, default=0.0), "direction": _DIR},
    "garbage": {"rate_hz": _Spec(float, 0.0, 1000.0, lo_open=True),
                "max_bytes": _Spec(int, 1, 2048),
                "direction": _Spec(str, default="down", choices=DIRECTIONS)},
    # GPS_RAW_INT meanwhile: fix_type >= 2 a standalone fix (default 3, 3D) with this noise,
    # 0 / 1 no fix at all (frozen)
    "rtk_dropout": {"gps_fix_type": _Spec(int, 0, 8, default=3),
                    "gps_pos_noise_m": _Spec(float, 0.0, 50.0, default=1.0),
                    "gps_vel_noise_mps": _Spec(float, 0.0, 5.0, default=0.1)},
    "rtk_jump": {"north_m": _Spec(float, -1000.0, 1000.0, default=0.0),
                 "east_m": _Spec(float, -1000.0, 1000.0, default=0.0),
                 "down_m": _Spec(float, -1000.0, 1000.0, default=0.0),
                 "vn_mps": _Spec(float, -50.0, 50.0, default=0.0),
                 "ve_mps": _Spec(float, -50.0, 50.0, default=0.0),
                 "vd_mps": _Spec(float, -50.0, 50.0, default=0.0)},
    "attitude_bias": {"roll_rad": _Spec(float, -0.5, 0.5, default=0.0),
                      "pitch_rad": _Spec(float, -0.5, 0.5, default=0.0)},
    "vibration": {"amplitude_rad": _Spec(float, 0.0, 0.2, lo_open=True)},
    "motor_out": {"motor": _Spec(int, 0, 5), "thrust_fraction": _Spec(float, 0.0, 1.0,
                                                                     default=0.0)},
    "payload_drop": {},
    "payload_pickup": {"mass_kg": _Spec(float, 0.0, 100.0, lo_open=True)},
    "gust_front": {"speed_mps": _Spec(float, 0.0, 50.0), "from_deg": _Spec(float, 0.0, 360.0)},
}
# at least one of these must be non-zero (a jump of nothing is a mistake in the file)
_NONZERO = {"rtk_jump": ("north_m", "east_m", "down_m", "vn_mps", "ve_mps", "vd_mps"),
            "attitude_bias": ("roll_rad", "pitch_rad")}


@dataclass(frozen=True)
class Fault:
    index: int                  # position in the file (0-based): the fault log's "index"
    kind: str
    start_s: float              # after the first switch to OFFBOARD, simulated seconds
    duration_s: float           # math.inf: until the end of the run (no "end" event)
    params: Mapping[str, Any] = field(default_factory=dict)   # kind fields, defaults filled

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    @property
    def is_link(self) -> bool:
        return self.kind in LINK_KINDS

    def __getitem__(self, name: str) -> Any:
        return self.params[name]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    faults: tuple[Fault, ...]
    source: str = "<memory>"

    @property
    def kinds(self) -> set[str]:
        return {f.kind for f in self.faults}


def _show(value: Any) -> str:
    return show_value(value, max_chars=60)


def _to_float(value: int | float, where: str) -> float:
    try:
        return float(value)
    except OverflowError:          # an integer beyond any double
        raise FaultFileError(f"{where}: must be finite, got an integer too large") from None


def _check(value: Any, spec: _Spec, where: str) -> Any:
    if spec.kind is str:
        if not isinstance(value, str):
            raise FaultFileError(f"{where}: must be a string, got {_show(value)}")
        if spec.choices and value not in spec.choices:
            raise FaultFileError(f"{where}: must be one of {', '.join(spec.choices)}, "
                                 f"got {_show(value)}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FaultFileError(f"{where}: must be a number, got {_show(value)}")
    if spec.kind is int:
        if isinstance(value, float):
            if not value.is_integer():           # also nan and inf
                raise FaultFileError(f"{where}: must be an integer, got {_show(value)}")
            value = int(value)
    else:
        value = _to_float(value, where)
        if not math.isfinite(value):
            raise FaultFileError(f"{where}: must be finite, got {_show(value)}")
    if spec.lo is not None:
        if spec.lo_open and not value > spec.lo:
            raise FaultFileError(f"{where}: must be > {spec.lo:g}, got {_show(value)}")
        if not spec.lo_open and not value >= spec.lo:
            raise FaultFileError(f"{where}: must be >= {spec.lo:g}, got {_show(value)}")
    if spec.hi is not None and not value <= spec.hi:
        raise FaultFileError(f"{where}: must be <= {spec.hi:g}, got {_show(value)}")
    return value


def _fault_from_table(table: Any, index: int, source: str) -> Fault:
    at = f"{source}: fault[{index}]"
    if not isinstance(table, dict):
        raise FaultFileError(f"{at}: must be a table ([[fault]])")
    kind = table.get("kind", _MISSING)
    if kind is _MISSING:
        raise FaultFileError(f"{at}.kind: missing")
    if not isinstance(kind, str) or kind not in KINDS:
        raise FaultFileError(f"{at}.kind: unknown kind {_show(kind)} "
                             f"(one of {', '.join(KINDS)})")
    specs = FIELDS[kind]
    for key in table:
        if key not in ("kind", "start_s", "duration_s") and key not in specs:
            raise FaultFileError(f"{at}.{show_key(key)}: unknown field for kind {kind}")
    if "start_s" not in table:
        raise FaultFileError(f"{at}.start_s: missing")
    start = _check(table["start_s"], _Spec(float, 0.0, 1e7), f"{at}.start_s")
    if "duration_s" in table:
        d = table["duration_s"]
        where = f"{at}.duration_s"
        if isinstance(d, bool) or not isinstance(d, (int, float)):
            raise FaultFileError(f"{where}: must be a number (or inf), got {_show(d)}")
        d = _to_float(d, where)
        if math.isnan(d) or not d > 0.0:
            raise FaultFileError(f"{where}: must be > 0 (or inf), got {_show(d)}")
    elif kind in ONE_SHOT_KINDS:
        d = math.inf
    else:
        raise FaultFileError(f"{at}.duration_s: missing (required for {kind}; "
                             f"inf: until the end)")
    params = {}
    for name, spec in specs.items():
        if name in table:
            params[name] = _check(table[name], spec, f"{at}.{name}")
        elif spec.default is not _MISSING:
            params[name] = spec.default
        else:
            raise FaultFileError(f"{at}.{name}: missing (required for {kind})")
    if kind == "latency" and params["jitter_s"] > params["mean_s"]:
        raise FaultFileError(f"{at}.jitter_s: must be <= mean_s ({params['mean_s']:g}), "
                             f"got {_show(params['jitter_s'])}")
    if kind in _NONZERO and not any(params[n] != 0.0 for n in _NONZERO[kind]):
        raise FaultFileError(f"{at}: {kind} needs at least one non-zero field of "
                             f"{', '.join(_NONZERO[kind])}")
    return Fault(index, kind, start, d, MappingProxyType(params))


# [flight]: how a client flies the scenario (flightctl faults run); the SITL only checks it
_FLIGHT_KEYS = {"mission": str, "payload_kg": (int, float)}


def _check_flight(table, source: str) -> None:
    if not isinstance(table, dict):
        raise FaultFileError(f"{source}: flight: must be a table ([flight])")
    for key, value in table.items():
        kind = _FLIGHT_KEYS.get(key)
        if kind is None:
            raise FaultFileError(f"{source}: flight.{show_key(key)}: unknown key (mission, payload_kg)")
        if isinstance(value, bool) or not isinstance(value, kind):
            raise FaultFileError(f"{source}: flight.{key}: wrong type, got {_show(value)}")
    kg = table.get("payload_kg", 0.0)
    if not 0.0 <= kg <= 20.0:
        raise FaultFileError(f"{source}: flight.payload_kg: must be in [0, 20] kg, got {_show(kg)}")


def scenario_from_dict(data: dict, source: str = "<memory>", default_name: str = "") -> Scenario:
    """Validate a parsed TOML document into a :class:`Scenario`."""
    for key in data:
        if key not in ("name", "description", "fault", "flight"):
            raise FaultFileError(f"{source}: {show_key(key)}: unknown key (name, description, [flight], [[fault]])")
    _check_flight(data.get("flight", {}), source)
    name = data.get("name", default_name or "faults")
    if not isinstance(name, str) or not name.strip():
        raise FaultFileError(f"{source}: name: must be a non-empty string, got {_show(name)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise FaultFileError(f"{source}: description: must be a string, "
                             f"got {_show(description)}")
    tables = data.get("fault")
    if tables is None:
        raise FaultFileError(f"{source}: fault: missing (at least one [[fault]] table)")
    if not isinstance(tables, list) or not tables:
        raise FaultFileError(f"{source}: fault: must be one or more [[fault]] tables")
    faults = tuple(_fault_from_table(t, i, source) for i, t in enumerate(tables))
    return Scenario(name, description, faults, source)


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a fault scenario file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise FaultFileError(f"{p}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise FaultFileError(f"{p.name}: cannot read: not UTF-8 text (byte {e.start})") from None
    try:
        data = tomllib.loads(text)
    except ValueError as e:     # TOMLDecodeError, and an integer past the 4300-digit limit
        raise FaultFileError(f"{p.name}: invalid TOML: {str(e).splitlines()[0]}") from None
    except RecursionError:      # arrays or inline tables nested hundreds deep
        raise FaultFileError(f"{p.name}: invalid TOML: nested too deeply") from None
    return scenario_from_dict(data, source=p.name, default_name=p.stem)
