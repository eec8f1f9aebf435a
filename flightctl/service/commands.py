"""The live-command checker: every MQTT command payload passes here before it can fly (docs/mqtt.md).

Pure on purpose: no sockets, no asyncio, no clock reads. The caller passes the wall clock (for
the authenticated ``ts``) and the monotonic clock (for the rate limit) in, so the whole policy is
testable with plain numbers, and the MQTT client stays a thin pipe.

A payload becomes either a :class:`Command` (safe to hand to the flight) or a :class:`Refusal`
with a one-line reason for the ack. The checks run in a fixed order, cheapest and least trusting
first, each in its own module:

1. size and UTF-8, then strict JSON (:mod:`~flightctl.service.strict_json`);
2. with a key, authentication: HMAC, ``ts``, ``nonce``, ``vehicle_id``, replay
   (:mod:`~flightctl.service.auth`);
3. rate (:mod:`~flightctl.service.policy`);
4. without a key, the optional ``vehicle_id`` (it must be this vehicle's), then the schema
   (:mod:`~flightctl.service.schema`);
5. envelope: speed, steady tilt and the leash, for a velocity and for every mission segment;
   then the flight state (:mod:`~flightctl.service.policy`).

:meth:`CommandChecker.check` never raises: whatever arrives, the flight gets an answer.
Built-in missions are read once, when the checker is built, not per command. The public names
of the split modules are re-exported here, so ``from flightctl.service.commands import ...``
keeps working.
"""

from __future__ import annotations

import math
from typing import Any

from flightctl.service.auth import (
    MAX_KEY_FILE_BYTES,
    MIN_KEY_BYTES,
    NONCE_CHARS,
    SIGNED_FIELDS,
    Authenticator,
    CommandKeyError,
    load_command_key,
    sign_command,
)
from flightctl.service.policy import (
    DEFAULT_LEASH,
    Envelope,
    FlightView,
    TokenBucket,
    check_envelope,
    check_state,
)
from flightctl.service.refusal import CATEGORIES, MAX_REASON_CHARS, Refusal, _Refused, one_line
from flightctl.service.schema import (
    COMMANDS,
    COMMON_FIELDS,
    DEFAULT_HOLD_S,
    FIELDS,
    HOLD_RANGE_S,
    INLINE_MISSION_FIELDS,
    INT64_MAX,
    INT64_MIN,
    MAX_ID_CHARS,
    Command,
    builtin_missions,
    known_command,
    parse_command,
    strip_vehicle_id,
    usable_id,
)
from flightctl.service.strict_json import MAX_JSON_DEPTH, decode_payload, strict_json_object

__all__ = [
    "CATEGORIES", "COMMANDS", "COMMON_FIELDS", "DEFAULT_HOLD_S", "DEFAULT_LEASH", "FIELDS", "HOLD_RANGE_S",
    "INLINE_MISSION_FIELDS", "INT64_MAX", "INT64_MIN", "MAX_ID_CHARS", "MAX_JSON_DEPTH", "MAX_KEY_FILE_BYTES",
    "MAX_REASON_CHARS", "MIN_KEY_BYTES", "NONCE_CHARS", "SIGNED_FIELDS", "Command", "CommandChecker",
    "CommandKeyError", "Envelope", "FlightView", "Refusal", "ack", "check_envelope", "check_state",
    "load_command_key", "parse_command", "sign_command", "strict_json_object",
]


class CommandChecker:
    """Turns each received payload into a Command or a Refusal, and counts them.

    ``vehicle_id``: this vehicle's id; with a ``key`` it is required, and every signed command
    must name it. ``stats`` holds ``received``, ``accepted``, ``refused`` and one counter per
    refusal category (:data:`CATEGORIES`). ``max_nonces`` bounds the replay store
    (authenticated mode only).
    """

    def __init__(self, envelope: Envelope, key: bytes | None = None, rate_per_s: float = 20.0, burst: int = 20,
                 max_age_s: float = 30.0, max_payload_bytes: int = 8192, max_nonces: int = 4096,
                 vehicle_id: str | None = None):
        if key is not None and len(key) < MIN_KEY_BYTES:
            raise ValueError(f"command key: {len(key)} bytes; needs at least {MIN_KEY_BYTES}")
        if not (math.isfinite(rate_per_s) and rate_per_s > 0 and burst >= 1):
            raise ValueError(f"rate limit must be > 0 per second with a burst >= 1 (got {rate_per_s}, {burst})")
        if not (math.isfinite(max_age_s) and max_age_s > 0 and max_payload_bytes >= 1 and max_nonces >= 1):
            raise ValueError("max_age_s, max_payload_bytes and max_nonces must be positive")
        if vehicle_id is not None and (not isinstance(vehicle_id, str) or not vehicle_id):
            raise ValueError(f"vehicle_id must be a non-empty string (got {vehicle_id!r})")
        if key is not None and vehicle_id is None:
            # a signed command must say which vehicle it is for, or one vehicle's could fly another
            raise ValueError("a command key needs the vehicle_id that signed commands must name")
        self.envelope = envelope
        self.vehicle_id = vehicle_id
        self.rate_per_s, self.burst, self.max_age_s = float(rate_per_s), int(burst), float(max_age_s)
        self.max_payload_bytes = int(max_payload_bytes)
        self._auth = Authenticator(key, vehicle_id, self.max_age_s, int(max_nonces)) if key is not None else None
        self._nonces = self._auth.nonces if self._auth is not None else None  # the replay store, for tests
        self._bucket = TokenBucket(self.rate_per_s, self.burst)
        self._builtins = builtin_missions()
        self.stats: dict[str, int] = {"received": 0, "accepted": 0, "refused": 0, **{c: 0 for c in CATEGORIES}}

    @property
    def authenticated(self) -> bool:
        return self._auth is not None

    def check(self, payload: bytes, now_unix_s: float, now_mono_s: float, flight: FlightView) -> Command | Refusal:
        """One payload in, one answer out; never raises."""
        self.stats["received"] += 1
        try:
            result: Command | Refusal = self._check(payload, now_unix_s, now_mono_s, flight)
        except _Refused as r:
            result, category = Refusal(r.ident, r.command, one_line(r.reason)), r.category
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
        obj = strict_json_object(decode_payload(payload, self.max_payload_bytes))
        if self._auth is not None:
            obj = self._auth.unwrap(obj, now_unix_s)  # an unauthenticated flood takes no rate tokens
        ident, name = usable_id(obj), known_command(obj)
        try:
            if not self._bucket.take(now_mono_s):
                raise _Refused("rate", f"rate limit: more than {self.rate_per_s:g} commands per second "
                                       f"(bursts of {self.burst})")
            if self._auth is None:
                obj = strip_vehicle_id(obj, self.vehicle_id)
            cmd = parse_command(obj, self._builtins)
            check_envelope(cmd, self.envelope, flight.start_ne_m)
            check_state(cmd, flight)
        except _Refused as r:
            raise r.stamped(ident, name) from None
        return cmd


def ack(result: Command | Refusal, now_unix_s: float) -> dict[str, Any]:
    """The ``flightctl/ID/ack`` payload for one checked command."""
    ok = isinstance(result, Command)
    return {"id": result.id, "ok": ok, "reason": "" if ok else result.reason,
            "command": result.command, "t_unix_s": now_unix_s}
