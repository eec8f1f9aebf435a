"""The live-command checker: every MQTT command payload passes here before it can fly (docs/mqtt.md).

Pure on purpose: no sockets, no asyncio, no clock reads. The caller passes the wall clock (for
the authenticated ``ts``) and the monotonic clock (for the rate limit) in, so the whole policy is
testable with plain numbers, and the MQTT client stays a thin pipe.

A payload becomes either a :class:`Command` (safe to hand to the flight) or a :class:`Refusal`
with a one-line reason for the ack. The checks run in a fixed order, cheapest and least trusting
first: size and UTF-8, strict JSON, authentication (with a key), rate, schema, envelope, state.
:meth:`CommandChecker.check` never raises: whatever arrives, the flight gets an answer.

Built-in missions are read once, when the checker is built, not per command.
"""

from __future__ import annotations

import hashlib
import heapq
import hmac
import json
import math
import re
import secrets
from dataclasses import dataclass
from functools import cache, partial
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Mapping

from flightctl.builtin_missions import NAMES as BUILTIN_MISSIONS
from flightctl.builtin_missions import builtin_path
from flightctl.control.base import CONTROLLERS
from flightctl.mission import Mission, MissionError, load_mission, mission_from_dict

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
# Refusal categories, in check order (``internal`` is a bug in this module, never expected).
CATEGORIES = ("size", "json", "auth", "rate", "schema", "envelope", "state", "internal")

MAX_ID_CHARS = 64
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
HOLD_RANGE_S = (0.1, 10.0)
DEFAULT_HOLD_S = 1.0
MAX_JSON_DEPTH = 32  # a mission inline is 5 deep; anything far deeper is an attack, not a command
NONCE_CHARS = (8, 64)
MIN_KEY_BYTES = 32
MAX_KEY_FILE_BYTES = 1 << 20
MAX_REASON_CHARS = 300
SIGNED_FIELDS = ("ts", "nonce")
_HMAC_HEX = re.compile(r"[0-9a-fA-F]{64}")


class CommandKeyError(ValueError):
    """A command key file that cannot be used (one line, names the file)."""


# ----------------------------------------------------------------------------- data


def _steady_tilt_rad(model_params: Any, mass_kg: float, k_att: float, speed_mps: float) -> float:
    """Tilt (rad) that holds ``speed_mps`` against drag at ``mass_kg`` (the design's attitude
    target times K_att). Module-level so the Envelope stays printable and comparable."""
    from flightctl.design import steady_attitude_target_rad  # scipy: only when gains are used

    return steady_attitude_target_rad(model_params, speed_mps, mass_kg) * k_att


@dataclass(frozen=True)
class Envelope:
    """What a live command may ask for: the gains file's top speed and a tilt limit."""

    max_speed_mps: float
    max_tilt_rad: float
    steady_tilt_rad: Callable[[float], float]  # horizontal speed (m/s) -> steady tilt it needs (rad)

    @classmethod
    def from_gains(cls, gains: Any, max_tilt_rad: float) -> "Envelope":
        """The envelope of a gains file; the steady tilt at the lightest mass of
        ``[envelope] mass_range_kg`` (drag tilts a light vehicle most: the worst case, docs/mqtt.md)."""
        lightest_kg = min(gains.envelope.mass_range_kg)
        tilt = partial(_steady_tilt_rad, gains.model, lightest_kg, gains.model.k_att)
        return cls(float(gains.envelope.max_speed_mps), float(max_tilt_rad), tilt)

    def speed_problem(self, speed_mps: float, what: str) -> str | None:
        """Why ``speed_mps`` is above the top speed (None when it is not)."""
        if speed_mps <= self.max_speed_mps:
            return None
        got, limit = _fmt_pair(speed_mps, self.max_speed_mps)
        return f"{what} {got} m/s is above the envelope's max_speed_mps {limit}"

    def tilt_problem(self, speed_mps: float, what: str) -> str | None:
        """Why holding ``speed_mps`` would need more tilt than allowed (None when it would not)."""
        tilt_rad = float(self.steady_tilt_rad(speed_mps))
        if tilt_rad <= self.max_tilt_rad:  # NaN fails this too
            return None
        got, limit = _fmt_pair(tilt_rad, self.max_tilt_rad)
        return (f"{what} {_fmt(speed_mps)} m/s needs a steady tilt of {got} rad against drag, "
                f"above the tilt limit {limit} rad")


@dataclass(frozen=True)
class FlightView:
    """What the checker needs to know of the flight right now (the caller decides ``hovering``)."""

    state: str
    hovering: bool
    controller: str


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


@dataclass(frozen=True)
class Refusal:
    """A refused payload: ``reason`` is one line saying exactly what was wrong."""

    id: str | int | None
    command: str | None
    reason: str


class _Refused(Exception):
    """Internal: one check failed. ``check`` turns it into a :class:`Refusal`."""

    def __init__(self, category: str, reason: str, ident: str | int | None = None, command: str | None = None):
        super().__init__(reason)
        self.category, self.reason, self.ident, self.command = category, reason, ident, command

    def stamped(self, ident: str | int | None, command: str | None) -> "_Refused":
        """The same refusal carrying the payload's id and command, once they can be trusted."""
        return _Refused(self.category, self.reason, ident, command)


# ----------------------------------------------------------------------------- text


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def _fmt_pair(value: float, limit: float) -> tuple[str, str]:
    """A value and its limit as text, with enough digits that they differ when they do."""
    a, b = _fmt(value), _fmt(limit)
    return (repr(float(value)), repr(float(limit))) if a == b else (a, b)


def _show(value: Any, max_chars: int = 40) -> str:
    """A short, escaped rendering of untrusted input for a reason (never multi-line)."""
    try:
        text = json.dumps(value, ensure_ascii=True)
    except (TypeError, ValueError, RecursionError):
        text = ascii(value)
    return text if len(text) <= max_chars else text[: max_chars - 3] + "..."


def _one_line(text: str) -> str:
    """Reasons go into one-line acks and logs: no line breaks or control characters, bounded."""
    flat = "".join(ch if ch.isprintable() else " " for ch in text)
    return flat if len(flat) <= MAX_REASON_CHARS else flat[: MAX_REASON_CHARS - 3] + "..."


def _json_type(value: Any) -> str:
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, bool):
        return "a boolean"
    if value is None:
        return "null"
    return "a number"


# ----------------------------------------------------------------------------- strict JSON


def _refuse_constant(name: str) -> Any:
    """json.loads accepts NaN and +-Infinity by default; a command never may."""
    raise _Refused("json", f"{name} is not allowed (numbers must be finite)")


def _finite_float(text: str) -> float:
    """1e999 parses to inf: refuse it like Infinity."""
    value = float(text)
    if not math.isfinite(value):
        raise _Refused("json", f"number {text[:32]} is not finite (overflows a double)")
    return value


def _bounded_int(text: str) -> int:
    """An integer too large for a double would make the envelope's arithmetic raise."""
    value = int(text)
    try:
        float(value)
    except OverflowError:
        raise _Refused("json", f"integer of {len(text)} digits is too large") from None
    return value


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """Two values for one field are ambiguous (different readers would pick different ones)."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise _Refused("json", f"duplicate field {_show(key)}")
            seen.add(key)
    return out


def _check_depth(value: Any) -> None:
    """Iterative (so it cannot itself recurse too deep): refuse absurd nesting deterministically."""
    stack = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_JSON_DEPTH:
            raise _Refused("json", f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
        children = node.values() if isinstance(node, dict) else node
        stack.extend((c, depth + 1) for c in children if isinstance(c, (dict, list)))


def strict_json_object(text: str, what: str = "payload") -> dict[str, Any]:
    """``text`` as a JSON object under the rules of docs/mqtt.md, or raise ``_Refused``."""
    try:
        value = json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float,
                           parse_int=_bounded_int, object_pairs_hook=_no_duplicates)
    except RecursionError:
        raise _Refused("json", f"JSON nested deeper than {MAX_JSON_DEPTH} levels") from None
    except ValueError as exc:  # JSONDecodeError, and int() past Python's digit limit
        raise _Refused("json", f"{what} is not valid JSON ({exc})") from None
    if not isinstance(value, dict):
        raise _Refused("json", f"{what} must be a JSON object (got {_json_type(value)})")
    _check_depth(value)
    return value


def _decode(payload: Any, max_payload_bytes: int) -> str:
    """Bytes to text: the size limit first, so nothing large is ever parsed."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise _Refused("json", f"payload must be bytes (got {type(payload).__name__})")
    size = len(payload) if not isinstance(payload, memoryview) else payload.nbytes
    if size > max_payload_bytes:
        raise _Refused("size", f"payload is {size} bytes, above the limit of {max_payload_bytes}")
    try:
        return bytes(payload).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _Refused("json", f"payload is not valid UTF-8 (byte {exc.start})") from None


# ----------------------------------------------------------------------------- rate and replay


class _TokenBucket:
    """``rate_per_s`` tokens a second, at most ``burst`` saved up; time from the caller."""

    def __init__(self, rate_per_s: float, burst: int):
        self.rate_per_s, self.burst = rate_per_s, burst
        self.tokens = float(burst)
        self.last_s: float | None = None

    def take(self, now_mono_s: float) -> bool:
        if self.last_s is not None and now_mono_s > self.last_s:  # a clock going back adds nothing
            self.tokens = min(float(self.burst), self.tokens + (now_mono_s - self.last_s) * self.rate_per_s)
        if self.last_s is None or now_mono_s > self.last_s:
            self.last_s = now_mono_s
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class _NonceStore:
    """Nonces seen within the replay window.

    An entry can go once its ``ts`` is older than the window: a replay of it would then fail the
    ``ts`` check anyway. When full it refuses new commands rather than forgetting old nonces, so
    a flood cannot flush the store and reopen a replay.
    """

    def __init__(self, max_age_s: float, capacity: int):
        self.max_age_s, self.capacity = max_age_s, capacity
        self._ts: dict[str, float] = {}
        self._by_ts: list[tuple[float, str]] = []

    def __len__(self) -> int:
        return len(self._ts)

    def admit(self, nonce: str, ts: float, now_unix_s: float) -> None:
        self._expire(now_unix_s)
        if nonce in self._ts:
            raise _Refused("auth", f"replay: nonce {_show(nonce)} was already used within {_fmt(self.max_age_s)} s")
        if len(self._ts) >= self.capacity:
            raise _Refused("auth", f"replay store full ({self.capacity} nonces within {_fmt(self.max_age_s)} s); "
                                   "command refused, retry later")
        self._ts[nonce] = ts
        heapq.heappush(self._by_ts, (ts, nonce))

    def _expire(self, now_unix_s: float) -> None:
        oldest_ok = now_unix_s - self.max_age_s
        while self._by_ts and self._by_ts[0][0] < oldest_ok:
            _, nonce = heapq.heappop(self._by_ts)
            del self._ts[nonce]


# ----------------------------------------------------------------------------- schema


def _usable_id(obj: dict[str, Any]) -> str | int | None:
    """The payload's id if it is a valid one (for the ack), else None."""
    value = obj.get("id")
    if isinstance(value, str) and 1 <= len(value) <= MAX_ID_CHARS:
        return value
    if isinstance(value, int) and not isinstance(value, bool) and INT64_MIN <= value <= INT64_MAX:
        return value
    return None


def _known_command(obj: dict[str, Any]) -> str | None:
    value = obj.get("command")
    return value if isinstance(value, str) and value in COMMANDS else None


def _require_id(obj: dict[str, Any]) -> str | int:
    ident = _usable_id(obj)
    if ident is not None:
        return ident
    rule = f"a string of 1-{MAX_ID_CHARS} characters or a 64-bit integer"
    if "id" not in obj:
        raise _Refused("schema", f"id is missing ({rule})")
    value = obj["id"]
    if isinstance(value, str):
        raise _Refused("schema", f"id is {len(value)} characters long ({rule})")
    if isinstance(value, int) and not isinstance(value, bool):
        raise _Refused("schema", f"id {_show(value)} is outside the 64-bit integer range")
    raise _Refused("schema", f"id must be {rule} (got {_show(value)})")


def _number(obj: dict[str, Any], command: str, field: str, default: float | None = None) -> float:
    """A finite int or float (not a bool: ``true`` is a typo, not 1)."""
    if field not in obj:
        if default is not None:
            return default
        raise _Refused("schema", f"{command}: {field} is missing (a number)")
    value = obj[field]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
        raise _Refused("schema", f"{command}: {field} must be a finite number (got {_show(value)})")
    return float(value)


def _parse_velocity(ident: str | int, obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    vn_mps = _number(obj, "velocity", "vn_mps")
    ve_mps = _number(obj, "velocity", "ve_mps")
    hold_s = _number(obj, "velocity", "hold_s", DEFAULT_HOLD_S)
    lo, hi = HOLD_RANGE_S
    if not lo <= hold_s <= hi:
        raise _Refused("schema", f"velocity: hold_s must be in [{lo:g}, {hi:g}] s (got {_fmt(hold_s)})")
    return Command(ident, "velocity", vn_mps=vn_mps, ve_mps=ve_mps, hold_s=hold_s)


def _inline_mission(doc: Any) -> Mission:
    """An inline mission, the TOML file's table as JSON, validated as a mission file is."""
    if not isinstance(doc, dict):
        raise _Refused("schema", "mission: mission must be an object {\"name\", \"segment\"} "
                                 f"(got {_json_type(doc)})")
    extra = sorted(k for k in doc if k not in INLINE_MISSION_FIELDS)
    if extra:
        raise _Refused("schema", f"mission: unknown field {_show(extra[0])} in the inline mission "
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
        raise _Refused("schema", f"mission: name must be a built-in mission, one of {names} (got {_show(name)})")
    return Command(ident, "mission", mission=builtins[name])


def _parse_controller(ident: str | int, obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    choices = ", ".join(CONTROLLERS)
    if "controller" not in obj:
        raise _Refused("schema", f"controller: controller is missing (one of {choices})")
    name = obj["controller"]
    if not isinstance(name, str) or name not in CONTROLLERS:
        raise _Refused("schema", f"controller: controller must be one of {choices} (got {_show(name)})")
    return Command(ident, "controller", controller=name)


def _parse_plain(ident: str | int, obj: dict[str, Any], builtins: Mapping[str, Mission]) -> Command:
    return Command(ident, obj["command"])


_PARSERS = MappingProxyType({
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
    name = _known_command(obj)
    if name is None:
        raise _Refused("schema", f"command {_show(obj['command'])} is not one of {', '.join(COMMANDS)}")
    allowed = COMMON_FIELDS + FIELDS[name]
    extra = sorted(k for k in obj if k not in allowed)
    if extra:
        takes = ", ".join(FIELDS[name]) or "no other fields"
        raise _Refused("schema", f"{name}: unknown field {_show(extra[0])} (it takes {takes})")
    return _PARSERS[name](ident, obj, builtins)


# ----------------------------------------------------------------------------- envelope and state


def _segment_speeds(mission: Mission) -> list[tuple[int, str, float]]:
    """(segment number, field, speed m/s) for every speed a mission can ask for.

    Velocity and sine segments as specified; a position segment's ``max_speed_mps`` too, since
    its outer loop may command up to that speed.
    """
    out = []
    for i, seg in enumerate(mission.segments, start=1):
        if seg.kind == "velocity":
            out.append((i, "velocity_ned_mps", math.hypot(*seg.velocity_ned_mps)))
        elif seg.kind == "sine":
            out.append((i, "amplitude_mps", abs(seg.amplitude_mps)))
        elif seg.kind == "position":
            out.append((i, "max_speed_mps", seg.max_speed_mps))
    return out


def check_envelope(cmd: Command, envelope: Envelope) -> None:
    """Speed and steady tilt for a velocity; the speed of every segment for a mission."""
    if cmd.command == "velocity":
        speed_mps = math.hypot(cmd.vn_mps, cmd.ve_mps)
        what = "velocity: speed"
        problem = envelope.speed_problem(speed_mps, what) or envelope.tilt_problem(speed_mps, what)
        if problem:
            raise _Refused("envelope", problem)
    elif cmd.command == "mission" and cmd.mission is not None:
        for i, field, speed_mps in _segment_speeds(cmd.mission):
            problem = envelope.speed_problem(speed_mps, f"mission {_show(cmd.mission.name)}: segment {i} {field}")
            if problem:
                raise _Refused("envelope", problem)


def check_state(cmd: Command, flight: FlightView) -> None:
    """Only abort before the vehicle is ours; a control-law switch only while hovering."""
    if cmd.command == "abort":
        if flight.state == "done":
            raise _Refused("state", "abort: the flight is already done")
        return
    if flight.state != "mission":
        raise _Refused("state", f"{cmd.command}: the flight is in state {_show(flight.state)}, not \"mission\" "
                                "(only abort is taken before the vehicle is ours)")
    if cmd.command == "controller" and not flight.hovering:
        raise _Refused("state", "controller: switching the control law only while hovering")


# ----------------------------------------------------------------------------- the checker


@cache
def _builtin_missions() -> Mapping[str, Mission]:
    """The shipped missions, read once (so ``check`` does no file I/O)."""
    return MappingProxyType({name: load_mission(builtin_path(name)) for name in BUILTIN_MISSIONS})


class CommandChecker:
    """Turns each received payload into a Command or a Refusal, and counts them.

    ``stats`` holds ``received``, ``accepted``, ``refused`` and one counter per refusal category
    (:data:`CATEGORIES`). ``max_nonces`` bounds the replay store (authenticated mode only).
    """

    def __init__(self, envelope: Envelope, key: bytes | None = None, rate_per_s: float = 20.0, burst: int = 20,
                 max_age_s: float = 30.0, max_payload_bytes: int = 8192, max_nonces: int = 4096):
        if key is not None and len(key) < MIN_KEY_BYTES:
            raise ValueError(f"command key: {len(key)} bytes; needs at least {MIN_KEY_BYTES}")
        if not (math.isfinite(rate_per_s) and rate_per_s > 0 and burst >= 1):
            raise ValueError(f"rate limit must be > 0 per second with a burst >= 1 (got {rate_per_s}, {burst})")
        if not (math.isfinite(max_age_s) and max_age_s > 0 and max_payload_bytes >= 1 and max_nonces >= 1):
            raise ValueError("max_age_s, max_payload_bytes and max_nonces must be positive")
        self.envelope = envelope
        self.rate_per_s, self.burst, self.max_age_s = float(rate_per_s), int(burst), float(max_age_s)
        self.max_payload_bytes = int(max_payload_bytes)
        self._key = bytes(key) if key is not None else None
        self._bucket = _TokenBucket(self.rate_per_s, self.burst)
        self._nonces = _NonceStore(self.max_age_s, int(max_nonces))
        self._builtins = _builtin_missions()
        self.stats: dict[str, int] = {"received": 0, "accepted": 0, "refused": 0, **{c: 0 for c in CATEGORIES}}

    @property
    def authenticated(self) -> bool:
        return self._key is not None

    def check(self, payload: bytes, now_unix_s: float, now_mono_s: float, flight: FlightView) -> Command | Refusal:
        """One payload in, one answer out; never raises."""
        self.stats["received"] += 1
        try:
            result: Command | Refusal = self._check(payload, now_unix_s, now_mono_s, flight)
        except _Refused as r:
            result, category = Refusal(r.ident, r.command, _one_line(r.reason)), r.category
        except Exception as exc:  # a bug here must cost one command, not the flight
            reason = f"internal error checking the command ({exc.__class__.__name__})"
            result, category = Refusal(None, None, reason), "internal"
        if isinstance(result, Command):
            self.stats["accepted"] += 1
        else:
            self.stats["refused"] += 1
            self.stats[category] += 1
        return result

    def _check(self, payload: Any, now_unix_s: float, now_mono_s: float, flight: FlightView) -> Command:
        obj = strict_json_object(_decode(payload, self.max_payload_bytes))
        if self._key is not None:
            obj = self._authenticate(obj, now_unix_s)
        ident, name = _usable_id(obj), _known_command(obj)
        try:
            if not self._bucket.take(now_mono_s):
                raise _Refused("rate", f"rate limit: more than {self.rate_per_s:g} commands per second "
                                       f"(bursts of {self.burst})")
            cmd = parse_command(obj, self._builtins)
            check_envelope(cmd, self.envelope)
            check_state(cmd, flight)
        except _Refused as r:
            raise r.stamped(ident, name) from None
        return cmd

    def _authenticate(self, wrapper: dict[str, Any], now_unix_s: float) -> dict[str, Any]:
        """The wrapper's HMAC, then ``ts`` and ``nonce``; returns the command without them.

        Nothing of an unauthenticated payload is trusted, not even its id; once the MAC holds,
        refusals (stale, replay) carry the sender's id so it can match the ack.
        """
        signed = self._verified_signed_text(wrapper)
        inner = strict_json_object(signed, "signed")
        try:
            ts = self._fresh_ts(inner, now_unix_s)
            nonce = inner.get("nonce")
            lo, hi = NONCE_CHARS
            if not isinstance(nonce, str) or not lo <= len(nonce) <= hi:
                raise _Refused("auth", f"signed: nonce must be a string of {lo}-{hi} characters (got {_show(nonce)})")
            self._nonces.admit(nonce, ts, now_unix_s)
        except _Refused as r:
            raise r.stamped(_usable_id(inner), _known_command(inner)) from None
        return {k: v for k, v in inner.items() if k not in SIGNED_FIELDS}

    def _verified_signed_text(self, wrapper: dict[str, Any]) -> str:
        """The ``signed`` string, once its HMAC-SHA256 under the key matches (constant time)."""
        if set(wrapper) != {"signed", "hmac"}:
            extra = sorted(set(wrapper) - {"signed", "hmac"})
            detail = f"unexpected field {_show(extra[0])}" if extra else "signed or hmac is missing"
            raise _Refused("auth", f"not authenticated: a command key is set, so the payload must be "
                                   f"{{\"signed\": ..., \"hmac\": ...}} and nothing else ({detail})")
        signed, mac_hex = wrapper["signed"], wrapper["hmac"]
        if not isinstance(signed, str):
            raise _Refused("auth", f"signed must be a string (the command's JSON), got {_json_type(signed)}")
        if not isinstance(mac_hex, str) or not _HMAC_HEX.fullmatch(mac_hex):
            raise _Refused("auth", "hmac must be 64 hex characters (HMAC-SHA256)")
        try:
            signed_bytes = signed.encode("utf-8")
        except UnicodeEncodeError:
            raise _Refused("auth", "signed is not encodable as UTF-8 (lone surrogate)") from None
        expected = hmac.new(self._key, signed_bytes, hashlib.sha256).digest()
        if not hmac.compare_digest(expected, bytes.fromhex(mac_hex)):
            raise _Refused("auth", "hmac does not match (wrong key or altered command)")
        return signed

    def _fresh_ts(self, inner: dict[str, Any], now_unix_s: float) -> float:
        if "ts" not in inner:
            raise _Refused("auth", "signed: ts is missing (the sender's clock, s since 1970)")
        ts = inner["ts"]
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(float(ts)):
            raise _Refused("auth", f"signed: ts must be a finite number (got {_show(ts)})")
        ts = float(ts)
        skew_s = abs(now_unix_s - ts)
        if not skew_s <= self.max_age_s:
            raise _Refused("auth", f"signed: ts is {_fmt(skew_s)} s from this clock (at most {_fmt(self.max_age_s)} s)")
        return ts


# ----------------------------------------------------------------------------- acks, keys, signing


def ack(result: Command | Refusal, now_unix_s: float) -> dict[str, Any]:
    """The ``flightctl/ID/ack`` payload for one checked command."""
    ok = isinstance(result, Command)
    return {"id": result.id, "ok": ok, "reason": "" if ok else result.reason,
            "command": result.command, "t_unix_s": now_unix_s}


def load_command_key(path: str | Path) -> bytes:
    """The secret of a ``--command-key`` file: the file's bytes, at least 32 of them."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = f.read(MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise CommandKeyError(f"command key {path}: cannot read ({exc.strerror or exc.__class__.__name__})") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise CommandKeyError(f"command key {path}: larger than {MAX_KEY_FILE_BYTES} bytes; not a key file")
    if len(data) < MIN_KEY_BYTES:
        raise CommandKeyError(f"command key {path}: {len(data)} bytes; needs at least {MIN_KEY_BYTES} bytes of secret")
    return data


def sign_command(command: dict[str, Any], key: bytes, now_unix_s: float, nonce: str | None = None) -> bytes:
    """A command wrapped and signed as docs/mqtt.md specifies (for tests and clients)."""
    inner = dict(command)
    inner["ts"] = now_unix_s
    inner["nonce"] = nonce if nonce is not None else secrets.token_hex(16)
    signed = json.dumps(inner, allow_nan=False)
    mac_hex = hmac.new(key, signed.encode("utf-8"), hashlib.sha256).hexdigest()
    return json.dumps({"signed": signed, "hmac": mac_hex}).encode("utf-8")
