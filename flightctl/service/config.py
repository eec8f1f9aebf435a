"""``flightctl serve --config FILE``: the companion service's configuration, validated in one place.

A TOML file with the sections below; every key can also be set as ``FLIGHTCTL_<SECTION>_<KEY>``
in the environment (``FLIGHTCTL_VEHICLE_CONNECT=udpin://0.0.0.0:14540``), which wins over the
file (systemd's ``Environment=``, a container's ``-e``). Secrets come only from files (a key in
the file or the environment is visible in ``ps``, the journal and backups): the MQTT password
from ``password_file``, the command key from ``command_key_file``, the MAVLink signing key from
``signing_key_file``; an MQTT URL with a password in it is refused.

    [vehicle]
    connect = "serial:///dev/ttyAMA0:921600"
    gains = "hexa960"          # shipped name or path
    engage = "pilot"           # pilot | auto
    [mqtt]                     # optional
    url = "mqtt://hexa1@broker.local:1883"
    password_file = "/etc/flightctl/mqtt-password"
    vehicle_id = "hexa1"
    command_key_file = "/etc/flightctl/command.key"   # optional
    [runs]
    dir = "/var/lib/flightctl/runs"
    keep = 100                 # newest runs kept; older ones deleted
    mcap = true                # each flight's topics also in flight.mcap
    [foxglove]                 # optional
    listen = "0.0.0.0:8765"    # the Foxglove WebSocket server, across flights

An unknown section or key, a wrong type or value, an unreadable file: one line
(:class:`ConfigError`), and ``serve`` exits 2 before it touches anything.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from flightctl.messages import show_key, show_value
from flightctl.tomlio import read_toml

ENV_PREFIX = "FLIGHTCTL_"
MAX_SECRET_FILE_BYTES = 1 << 20


class ConfigError(ValueError):
    """A configuration that cannot be served (one line, names the file, section and key)."""


@dataclass(frozen=True)
class VehicleConfig:
    connect: str
    gains: str
    engage: str = "pilot"
    baud: int | None = None  # serial, where the URL gives none
    flow_control: str = "none"  # serial: none | rtscts (hardware flow control, TELEM ports wire CTS/RTS)
    controller: str = "rmismc"
    max_tilt_rad: float | None = None  # None: the gains file's u_max_rad
    mission: str | None = None  # shipped name or file: flown at each engagement (else live MQTT commands)
    takeoff_alt_m: float | None = None  # engage = "auto" only: arm and take off to this height first
    clock: str = "wall"
    system_id: int | None = None
    component_id: int = 191
    target_system: int | None = None
    signing_key_file: str | None = None
    gcs: str | None = None  # a ground station sharing the link (any URL form)
    realtime_priority: int = 0
    fetch_ulog: bool = False  # after each flight, the autopilot's ULog into its run folder
    silence_s: float = 3.0  # the vehicle silent this long while flightctl waits: reconnect


@dataclass(frozen=True)
class MqttConfig:
    url: str
    vehicle_id: str
    password_file: str | None = None
    command_key_file: str | None = None
    tls_ca_file: str | None = None
    telemetry_hz: float = 10.0


@dataclass(frozen=True)
class RunsConfig:
    dir: str = "runs"  # default: $STATE_DIRECTORY/runs under systemd (/var/lib/flightctl/runs), else ./runs
    keep: int = 100  # newest run folders kept (about 140 MB per hour of flight, 210 MB with flight.mcap)
    mcap: bool = True  # each flight's topics also in its flight.mcap


@dataclass(frozen=True)
class FoxgloveConfig:
    listen: str  # [HOST:]PORT of the Foxglove WebSocket server (PORT alone: 127.0.0.1)


@dataclass(frozen=True)
class LogConfig:
    level: str = "info"


@dataclass(frozen=True)
class ServeConfig:
    vehicle: VehicleConfig
    mqtt: MqttConfig | None = None
    runs: RunsConfig = field(default_factory=RunsConfig)
    log: LogConfig = field(default_factory=LogConfig)
    foxglove: FoxgloveConfig | None = None
    source: str = "<config>"


# (key, type, required, allowed values or (lo, hi) range or None)
_SECTIONS: dict[str, tuple[type, list[tuple[str, type, bool, Any]]]] = {
    "vehicle": (VehicleConfig, [
        ("connect", str, True, None), ("gains", str, True, None), ("engage", str, False, ("pilot", "auto")),
        ("baud", int, False, (50, 20_000_000)), ("flow_control", str, False, ("none", "rtscts")),
        ("controller", str, False, None), ("max_tilt_rad", float, False, (0.05, 1.0)),
        ("mission", str, False, None), ("takeoff_alt_m", float, False, (1.0, 120.0)),
        ("clock", str, False, ("wall", "vehicle", "lockstep")), ("system_id", int, False, (1, 255)),
        ("component_id", int, False, (1, 255)), ("target_system", int, False, (1, 255)),
        ("signing_key_file", str, False, None), ("gcs", str, False, None),
        ("realtime_priority", int, False, (0, 99)), ("fetch_ulog", bool, False, None),
        ("silence_s", float, False, (0.5, 60.0)),
    ]),
    "mqtt": (MqttConfig, [
        ("url", str, True, None), ("vehicle_id", str, True, None), ("password_file", str, False, None),
        ("command_key_file", str, False, None), ("tls_ca_file", str, False, None),
        ("telemetry_hz", float, False, (0.2, 50.0)),
    ]),
    "runs": (RunsConfig, [("dir", str, False, None), ("keep", int, False, (1, 100_000)), ("mcap", bool, False, None)]),
    "foxglove": (FoxgloveConfig, [("listen", str, True, None)]),
    "log": (LogConfig, [("level", str, False, ("debug", "info", "warning", "error"))]),
}
_SECRET_FILES = {("vehicle", "signing_key_file"), ("mqtt", "password_file"), ("mqtt", "command_key_file"),
                 ("mqtt", "tls_ca_file")}
_SECRET_HINTS = {"password": "password_file", "command_key": "command_key_file", "signing_key": "signing_key_file",
                 "key": "command_key_file"}


def env_name(section: str, key: str) -> str:
    return f"{ENV_PREFIX}{section.upper()}_{key.upper()}"


def _from_env(text: str, kind: type, where: str) -> Any:
    """An environment variable's text as the key's type."""
    if kind is str:
        return text
    if kind is bool:
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise ConfigError(f"{where} must be true or false (got {show_value(text)})")
    try:
        return kind(text.strip())
    except ValueError:
        raise ConfigError(f"{where} must be {'an integer' if kind is int else 'a number'} (got {show_value(text)})") \
            from None


def _value(where: str, value: Any, kind: type, rule: Any) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false (got {show_value(value)})")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer (got {show_value(value)})")
    elif kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number (got {show_value(value)})")
        try:
            value = float(value)
        except OverflowError:
            raise ConfigError(f"{where} must be finite (got an integer too large for a float)") from None
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite (got {value!r})")
    elif not isinstance(value, str):
        raise ConfigError(f"{where} must be a string (got {show_value(value)})")
    elif "".join(value.splitlines()) != value or not value.strip():
        raise ConfigError(f"{where} must be one non-empty line (got {show_value(value)})")
    if isinstance(rule, tuple) and rule and isinstance(rule[0], str):
        if value not in rule:
            raise ConfigError(f"{where} must be one of {', '.join(rule)} (got {show_value(value)})")
    elif isinstance(rule, tuple):
        lo, hi = rule
        if not lo <= value <= hi:
            raise ConfigError(f"{where} must be in [{lo:g}, {hi:g}] (got {value:g})")
    return value


def parse_config(doc: Mapping[str, Any], env: Mapping[str, str], source: str = "<config>") -> ServeConfig:
    """Validate a parsed TOML document with the environment's overrides (no file is read here)."""
    if not isinstance(doc, Mapping):
        raise ConfigError(f"{source}: not a TOML table")
    unknown = sorted(set(doc) - set(_SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown section [{show_key(unknown[0])}] (sections: {', '.join(_SECTIONS)})")
    parts: dict[str, Any] = {}
    for section, (cls, keys) in _SECTIONS.items():
        table = doc.get(section, {})
        if not isinstance(table, Mapping):
            raise ConfigError(f"{source}: [{section}] must be a table")
        names = [k for k, *_ in keys]
        for key in sorted(set(table) - set(names)):
            hint = f" (secrets come from files: use {_SECRET_HINTS[key]})" if key in _SECRET_HINTS else ""
            raise ConfigError(f"{source}: [{section}] {show_key(key)} is not a known key{hint}")
        prefix = env_name(section, "")
        for name in sorted(n for n in env if n.startswith(prefix)):
            key = name[len(prefix):].lower()
            if key not in names:
                hint = f" (secrets come from files: use {env_name(section, _SECRET_HINTS[key])})" \
                    if key in _SECRET_HINTS else ""
                raise ConfigError(f"environment: {name} is not a known key of [{section}]{hint}")
        values: dict[str, Any] = {}
        for key, kind, required, rule in keys:
            where = f"{source}: [{section}] {key}"
            if env_name(section, key) in env:
                where = f"environment: {env_name(section, key)}"
                raw = _from_env(env[env_name(section, key)], kind, where)
            elif key in table:
                raw = table[key]
            else:
                continue
            values[key] = _value(where, raw, kind, rule)
        present = section in doc or bool(values)
        if section in ("mqtt", "foxglove") and not present:
            continue
        if not present and section == "vehicle":
            raise ConfigError(f"{source}: [vehicle] is missing (connect and gains at least)")
        for key, kind, required, rule in keys:
            if required and key not in values:
                raise ConfigError(f"{source}: [{section}] {key} is missing (or {env_name(section, key)})")
        parts[section] = cls(**values)
    if "dir" not in doc.get("runs", {}) and env_name("runs", "dir") not in env and env.get("STATE_DIRECTORY"):
        # systemd's StateDirectory= (/var/lib/flightctl), not the working directory (/ under systemd)
        parts["runs"] = replace(parts["runs"], dir=str(Path(env["STATE_DIRECTORY"].split(":")[0]) / "runs"))
    cfg = ServeConfig(source=source, **parts)
    _check(cfg)
    return cfg


def _check(cfg: ServeConfig) -> None:
    """What holds across keys, and the values other modules know how to judge."""
    from flightctl.control.base import CONTROLLERS
    from flightctl.mavlink.link import LinkError, parse_url

    src, v = cfg.source, cfg.vehicle
    try:
        parse_url(v.connect, v.baud)
        if v.gcs is not None:
            parse_url(v.gcs)
    except LinkError as exc:
        raise ConfigError(f"{src}: [vehicle] {exc}") from None
    if v.controller not in CONTROLLERS:
        raise ConfigError(f"{src}: [vehicle] controller must be one of {', '.join(CONTROLLERS)} (got {v.controller!r})")
    if v.takeoff_alt_m is not None and v.engage != "auto":
        raise ConfigError(f"{src}: [vehicle] takeoff_alt_m arms and takes off: only with engage = \"auto\"")
    if cfg.foxglove is not None:
        from flightctl.viewer.listen import ListenError, parse_listen

        try:
            parse_listen(cfg.foxglove.listen)
        except ListenError as exc:
            raise ConfigError(f"{src}: [foxglove] listen: {str(exc).replace('bad --foxglove ', '')}") from None
    if cfg.mqtt is not None:
        from flightctl.service.mqtt import MqttUrlError, check_vehicle_id, parse_mqtt_url

        try:
            url = parse_mqtt_url(cfg.mqtt.url)
            check_vehicle_id(cfg.mqtt.vehicle_id)
        except MqttUrlError as exc:
            raise ConfigError(f"{src}: [mqtt] {exc}") from None
        if url.password is not None:
            raise ConfigError(f"{src}: [mqtt] url carries a password: put it in password_file (a URL shows in ps "
                              "and logs)")
        if cfg.mqtt.tls_ca_file is not None and not url.tls:
            raise ConfigError(f"{src}: [mqtt] tls_ca_file needs an mqtts:// url (got {url})")
    elif v.mission is None:
        raise ConfigError(f"{src}: nothing to fly: give [vehicle] mission or an [mqtt] section for live commands")


def read_secret(path: str, what: str, strip: bool = False) -> bytes:
    """A secret from its file (one line for errors, never the content)."""
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_SECRET_FILE_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot read ({exc.strerror or exc.__class__.__name__})") from None
    if len(data) > MAX_SECRET_FILE_BYTES:
        raise ConfigError(f"{what} {path}: larger than {MAX_SECRET_FILE_BYTES} bytes; not a secret file")
    return data.strip() if strip else data


def load_config(path: str | Path, env: Mapping[str, str] | None = None) -> ServeConfig:
    """Read, parse and validate ``path`` with ``env`` (default: the process environment)."""
    path = Path(path)
    doc = read_toml(path, ConfigError)
    cfg = parse_config(doc, os.environ if env is None else env, str(path))
    for section, key in _SECRET_FILES:  # readable now: a service must not fail at its first flight
        part = getattr(cfg, section)
        file = getattr(part, key, None) if part is not None else None
        if file is not None:
            read_secret(file, f"{path}: [{section}] {key}")
    return cfg
