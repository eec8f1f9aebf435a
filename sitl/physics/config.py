"""Vehicle description: TOML file -> validated, frozen dataclasses.

A vehicle file has one table per dataclass below (``[body]``, ``[motors]`` ...). Every field is
checked for type, length and range; the first problem raises :class:`VehicleFileError` with a
one-line message naming the file and the field, e.g.
``hexa960.toml: motors.tau_s: must be > 0, got -0.05``. Unknown keys are rejected too, so a typo
cannot silently fall back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

VEHICLES_DIR = Path(__file__).resolve().parents[1] / "vehicles"  # sitl/vehicles: the vehicle files, not only the physics
DEFAULT_VEHICLE = VEHICLES_DIR / "hexa960.toml"


class VehicleFileError(ValueError):
    """A vehicle file is missing, unreadable or has an invalid field (one-line message)."""


def _f(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
       n: int | None = None, default: Any = dataclasses.MISSING, kind: type = float):
    """A validated field: `lo`/`hi` bounds (`lo_open`: strict lower bound), `n`: vector length."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "n": n, "kind": kind}
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    if isinstance(default, list):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class Meta:
    name: str = field(default="vehicle", metadata={"kind": str})
    description: str = field(default="", metadata={"kind": str})


@dataclass(frozen=True)
class Body:
    mass_kg: float = _f(0.0, 100.0, lo_open=True)
    inertia_kg_m2: tuple = _f(0.0, 100.0, lo_open=True, n=3)      # Ixx, Iyy, Izz about the CG
    arm_length_m: float = _f(0.0, 5.0, lo_open=True)              # rotor axis to centre
    cg_offset_m: tuple = _f(-0.5, 0.5, n=3, default=[0.0, 0.0, 0.0])  # CG from rotor centre, FRD
    gravity_mps2: float = _f(0.0, 20.0, lo_open=True, default=9.81)


@dataclass(frozen=True)
class Motors:
    max_thrust_n: float = _f(0.0, 1000.0, lo_open=True)           # per rotor, static
    tau_s: float = _f(0.0, 1.0, lo_open=True)                     # first-order spin-up lag
    torque_coeff_m: float = _f(0.0, 1.0)                          # k_M / k_T: N m per N
    max_speed_radps: float = _f(0.0, 20000.0, lo_open=True)       # rotor speed at full command
    idle_norm: float = _f(0.0, 0.5, default=0.05)                 # armed idle command


@dataclass(frozen=True)
class Drag:
    linear_ns_per_m: tuple = _f(0.0, 100.0, n=3)                  # N per m/s, body axes
    quadratic_ns2_per_m2: tuple = _f(0.0, 100.0, n=3)             # N per (m/s)^2, body axes
    rotor_flap_nm_s_per_m: float = _f(0.0, 10.0, default=0.0)     # flapping moment per m/s
    angular_nm_s_per_rad: float = _f(0.0, 10.0, default=0.0)      # rotational damping


@dataclass(frozen=True)
class AttitudeControl:
    att_p_per_s: tuple = _f(0.0, 50.0, lo_open=True, n=3)         # attitude error -> rate sp
    rate_p_nm_s: tuple = _f(0.0, 100.0, n=3)                      # N m per rad/s
    rate_i_nm: tuple = _f(0.0, 100.0, n=3)                        # N m per rad (integral)
    rate_d_nm_s2: tuple = _f(0.0, 10.0, n=3)                      # N m per rad/s^2
    rate_int_lim_nm: tuple = _f(0.0, 100.0, n=3)                  # integrator clamp
    rate_max_radps: tuple = _f(0.0, 20.0, lo_open=True, n=3)
    rate_d_cutoff_hz: float = _f(1.0, 200.0, default=30.0)        # D-term low-pass
    tilt_max_rad: float = _f(0.0, 1.5, lo_open=True, default=0.7854)


@dataclass(frozen=True)
class PositionControl:
    xy_p_per_s: float = _f(0.0, 10.0)
    z_p_per_s: float = _f(0.0, 10.0)
    xy_vel_p_acc: float = _f(0.0, 20.0)                           # 1/s  (MPC_XY_VEL_P_ACC)
    xy_vel_i_acc: float = _f(0.0, 20.0)                           # 1/s^2
    xy_vel_d_acc: float = _f(0.0, 10.0)                           # -
    z_vel_p_acc: float = _f(0.0, 20.0)
    z_vel_i_acc: float = _f(0.0, 20.0)
    z_vel_d_acc: float = _f(0.0, 10.0)
    xy_vel_max_mps: float = _f(0.0, 30.0, lo_open=True)
    z_vel_max_up_mps: float = _f(0.0, 10.0, lo_open=True)
    z_vel_max_down_mps: float = _f(0.0, 10.0, lo_open=True)
    tilt_max_rad: float = _f(0.0, 1.5, lo_open=True)
    thrust_min_norm: float = _f(0.0, 0.5)
    thrust_max_norm: float = _f(0.5, 1.0)
    hover_thrust_norm: float = _f(0.05, 0.95)                     # initial guess (MPC_THR_HOVER)
    takeoff_speed_mps: float = _f(0.1, 5.0, default=1.5)
    land_speed_mps: float = _f(0.1, 3.0, default=0.7)


@dataclass(frozen=True)
class HoverThrustEstimator:
    process_noise_per_s: float = _f(0.0, 1.0, lo_open=True)       # hover-thrust random walk
    accel_noise_mps2: float = _f(0.0, 100.0, lo_open=True)        # measurement std
    thrust_range_norm: tuple = _f(0.0, 1.0, n=2)                  # [min, max] of the estimate


@dataclass(frozen=True)
class Sensors:
    gyro_noise_radps: float = _f(0.0, 1.0)
    accel_noise_mps2: float = _f(0.0, 10.0)
    vibration_accel_mps2: float = _f(0.0, 20.0)                   # at full rotor speed
    vibration_gyro_radps: float = _f(0.0, 2.0)
    attitude_noise_rad: float = _f(0.0, 0.2)                      # estimate error (Gauss-Markov)
    rtk_latency_s: float = _f(0.0, 2.0)
    rtk_rate_hz: float = _f(1.0, 500.0, lo_open=True)
    rtk_pos_noise_m: float = _f(0.0, 10.0)
    rtk_vel_noise_mps: float = _f(0.0, 5.0)
    attitude_noise_tau_s: float = _f(0.01, 100.0, default=2.0)
    gps_fix_type: int = _f(0, 8, kind=int, default=6)            # 6 = RTK fixed
    gps_satellites: int = _f(0, 60, kind=int, default=22)
    home_lat_deg: float = _f(-90.0, 90.0, default=47.397742)
    home_lon_deg: float = _f(-180.0, 180.0, default=8.545594)
    home_alt_m: float = _f(-500.0, 9000.0, default=488.0)


@dataclass(frozen=True)
class Wind:
    steady_ned_mps: tuple = _f(-50.0, 50.0, n=3, default=[0.0, 0.0, 0.0])
    gust_sigma_mps: float = _f(0.0, 20.0, default=0.0)            # Dryden intensity (horizontal)
    gust_length_m: float = _f(1.0, 2000.0, default=100.0)         # Dryden length scale


@dataclass(frozen=True)
class Payload:
    mass_kg: float = _f(0.0, 100.0, default=0.0)
    inertia_kg_m2: tuple = _f(0.0, 100.0, n=3, default=[0.0, 0.0, 0.0])  # added about the CG
    attach_time_s: float = _f(-1.0, 1e6, default=-1.0)            # <0: never, 0: from start


@dataclass(frozen=True)
class Sim:
    physics_rate_hz: float = _f(250.0, 5000.0)
    control_rate_hz: float = _f(50.0, 5000.0, default=250.0)   # IMU + attitude/rate loop + mixer
    position_rate_hz: float = _f(10.0, 1000.0, default=50.0)   # position/velocity loop + HTE


@dataclass(frozen=True)
class VehicleConfig:
    meta: Meta
    body: Body
    motors: Motors
    drag: Drag
    attitude_control: AttitudeControl
    position_control: PositionControl
    hover_thrust_estimator: HoverThrustEstimator
    sensors: Sensors
    wind: Wind
    payload: Payload
    sim: Sim
    source: str = "<memory>"

    def with_changes(self, **sections: dict) -> "VehicleConfig":
        """Copy with fields of some sections replaced: ``cfg.with_changes(body={"mass_kg": 7})``.

        The result is validated like a file.
        """
        new = {}
        for name, changes in sections.items():
            sec = getattr(self, name)
            new[name] = replace(sec, **{k: (tuple(v) if isinstance(v, list) else v)
                                        for k, v in changes.items()})
        cfg = replace(self, **new)
        for f in fields(cfg):
            if f.name != "source":
                _validate_section(getattr(cfg, f.name), f.name, cfg.source)
        return cfg

    @property
    def physics_dt_s(self) -> float:
        return 1.0 / self.sim.physics_rate_hz


def show_key(key: str) -> str:
    """A key of the file as a one-line message can show it (TOML keys may hold line breaks)."""
    return key if key.isprintable() else repr(key)


def show_value(value: Any, max_chars: int | None = None) -> str:
    """``repr`` for a one-line message, cut to ``max_chars`` (Python refuses to print an integer
    of more than 4300 digits, and a TOML hex literal can be one; a list can be nested deeper
    than repr recurses)."""
    try:
        text = repr(value)
    except ValueError:
        return "an integer too long to print"
    except RecursionError:
        return "a value nested too deep to print"
    return text if max_chars is None or len(text) <= max_chars else text[: max_chars - 3] + "..."


def _check_value(value: Any, meta: dict, where: str) -> Any:
    kind = meta.get("kind", float)
    n = meta.get("n")
    if kind is str:
        if not isinstance(value, str):
            raise VehicleFileError(f"{where}: must be a string, got {show_value(value)}")
        return value
    if n is not None:
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise VehicleFileError(f"{where}: must be a list of {n} numbers, got {show_value(value)}")
        return tuple(_check_scalar(v, meta, f"{where}[{i}]") for i, v in enumerate(value))
    return _check_scalar(value, meta, where)


def _check_scalar(value: Any, meta: dict, where: str) -> float | int:
    kind = meta.get("kind", float)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise VehicleFileError(f"{where}: must be a number, got {show_value(value)}")
    if kind is int and not isinstance(value, int):
        raise VehicleFileError(f"{where}: must be an integer, got {show_value(value)}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer beyond any double
        finite = False
    if not finite:
        raise VehicleFileError(f"{where}: must be finite, got {show_value(value)}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None:
        if meta.get("lo_open") and not value > lo:
            raise VehicleFileError(f"{where}: must be > {lo}, got {value!r}")
        if not meta.get("lo_open") and not value >= lo:
            raise VehicleFileError(f"{where}: must be >= {lo}, got {value!r}")
    if hi is not None and not value <= hi:
        raise VehicleFileError(f"{where}: must be <= {hi}, got {value!r}")
    return kind(value)


def _validate_section(sec: Any, name: str, source: str) -> None:
    for f in fields(sec):
        _check_value(getattr(sec, f.name), f.metadata, f"{source}: {name}.{f.name}")


def _build_section(cls: type, table: Any, name: str, source: str) -> Any:
    if not isinstance(table, dict):
        raise VehicleFileError(f"{source}: [{name}]: must be a table")
    known = {f.name for f in fields(cls)}
    for key in table:
        if key not in known:
            raise VehicleFileError(f"{source}: {name}.{show_key(key)}: unknown field")
    kwargs = {}
    for f in fields(cls):
        where = f"{source}: {name}.{f.name}"
        if f.name in table:
            kwargs[f.name] = _check_value(table[f.name], f.metadata, where)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise VehicleFileError(f"{where}: missing")
    return cls(**kwargs)


_SECTIONS = {f.name: f.type for f in fields(VehicleConfig) if f.name != "source"}
_SECTION_CLASSES = {
    "meta": Meta, "body": Body, "motors": Motors, "drag": Drag,
    "attitude_control": AttitudeControl, "position_control": PositionControl,
    "hover_thrust_estimator": HoverThrustEstimator, "sensors": Sensors, "wind": Wind,
    "payload": Payload, "sim": Sim,
}
_OPTIONAL_SECTIONS = {"meta", "wind", "payload"}


def config_from_dict(data: dict, source: str = "<memory>") -> VehicleConfig:
    """Validate a parsed TOML document into a :class:`VehicleConfig`."""
    for key in data:
        if key not in _SECTION_CLASSES:
            raise VehicleFileError(f"{source}: [{show_key(key)}]: unknown section")
    sections = {}
    for name, cls in _SECTION_CLASSES.items():
        if name not in data:
            if name in _OPTIONAL_SECTIONS:
                sections[name] = cls()
                continue
            raise VehicleFileError(f"{source}: [{name}]: missing section")
        sections[name] = _build_section(cls, data[name], name, source)
    hte = sections["hover_thrust_estimator"]
    if hte.thrust_range_norm[0] >= hte.thrust_range_norm[1]:
        raise VehicleFileError(
            f"{source}: hover_thrust_estimator.thrust_range_norm: min must be < max")
    pc = sections["position_control"]
    if pc.thrust_min_norm >= pc.thrust_max_norm:
        raise VehicleFileError(
            f"{source}: position_control.thrust_min_norm: must be < thrust_max_norm")
    return VehicleConfig(**sections, source=source)


def load_vehicle(path: str | Path | None = None) -> VehicleConfig:
    """Load and validate a vehicle file (default: the packaged hexa960.toml)."""
    p = Path(path) if path is not None else DEFAULT_VEHICLE
    if not p.exists() and not p.suffix and (VEHICLES_DIR / f"{p}.toml").exists():
        p = VEHICLES_DIR / f"{p}.toml"      # allow a bare vehicle name, e.g. "hexa960"
    try:
        text = p.read_text()
    except OSError as e:
        raise VehicleFileError(f"{p}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise VehicleFileError(f"{p}: cannot read: not UTF-8 text (byte {e.start})") from None
    try:
        data = tomllib.loads(text)
    except ValueError as e:  # TOMLDecodeError, and an integer past Python's 4300-digit limit
        raise VehicleFileError(f"{p.name}: invalid TOML: {e}") from None
    except RecursionError:  # arrays or inline tables nested hundreds deep
        raise VehicleFileError(f"{p.name}: invalid TOML: nested too deeply") from None
    return config_from_dict(data, source=p.name)
