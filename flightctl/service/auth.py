"""Authenticated commands (``--command-key``): the HMAC wrapper, freshness, the vehicle, replays.

With a key every payload must be ``{"signed": TEXT, "hmac": HEX}`` and nothing else. The checks
run in this order, each refusal in category ``auth``:

1. the wrapper's shape, then HMAC-SHA256 over the UTF-8 bytes of ``signed`` under the key
   (constant-time compare). Until it holds nothing of the payload is trusted, not even its id;
2. ``signed`` as strict JSON (category ``json``, like the outer payload);
3. ``ts`` within ``max_age_s`` of this clock;
4. ``nonce``, a string of 8-64 characters;
5. ``vehicle_id``, equal to this vehicle's: a command signed for one vehicle of a fleet sharing
   a key cannot be replayed to another;
6. the nonce not seen within the window (a replay), then remembered.

Refusals from step 3 on carry the sender's id and command, since the MAC vouches for them. The
command comes back without ``ts``, ``nonce`` and ``vehicle_id`` for the schema check.
"""

from __future__ import annotations

import hashlib
import heapq
import hmac
import json
import math
import re
import secrets
from pathlib import Path
from typing import Any

from flightctl.service.refusal import _Refused, fmt, json_type, show
from flightctl.service.schema import known_command, usable_id
from flightctl.service.strict_json import strict_json_object

NONCE_CHARS = (8, 64)
MIN_KEY_BYTES = 32
MAX_KEY_FILE_BYTES = 1 << 20
SIGNED_FIELDS = ("ts", "nonce", "vehicle_id")
_HMAC_HEX = re.compile(r"[0-9a-fA-F]{64}")


class CommandKeyError(ValueError):
    """A command key file that cannot be used (one line, names the file)."""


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
            raise _Refused("auth", f"replay: nonce {show(nonce)} was already used within {fmt(self.max_age_s)} s")
        if len(self._ts) >= self.capacity:
            raise _Refused("auth", f"replay store full ({self.capacity} nonces within {fmt(self.max_age_s)} s); "
                                   "command refused, retry later")
        self._ts[nonce] = ts
        heapq.heappush(self._by_ts, (ts, nonce))

    def _expire(self, now_unix_s: float) -> None:
        oldest_ok = now_unix_s - self.max_age_s
        while self._by_ts and self._by_ts[0][0] < oldest_ok:
            _, nonce = heapq.heappop(self._by_ts)
            del self._ts[nonce]


class Authenticator:
    """Unwraps signed payloads for one vehicle under one key (the check order: module docstring)."""

    def __init__(self, key: bytes, vehicle_id: str, max_age_s: float, max_nonces: int):
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"command key: {len(key)} bytes; needs at least {MIN_KEY_BYTES}")
        if not isinstance(vehicle_id, str) or not vehicle_id:
            raise ValueError("authenticated commands need the vehicle id they must name (vehicle_id)")
        self._key, self.vehicle_id, self.max_age_s = bytes(key), vehicle_id, float(max_age_s)
        self.nonces = _NonceStore(self.max_age_s, int(max_nonces))

    def unwrap(self, wrapper: dict[str, Any], now_unix_s: float) -> dict[str, Any]:
        """The authenticated command without ``ts``, ``nonce`` and ``vehicle_id``, or raise ``_Refused``."""
        inner = strict_json_object(self._verified_signed_text(wrapper), "signed")
        try:
            ts = self._fresh_ts(inner, now_unix_s)
            nonce = inner.get("nonce")
            lo, hi = NONCE_CHARS
            if not isinstance(nonce, str) or not lo <= len(nonce) <= hi:
                raise _Refused("auth", f"signed: nonce must be a string of {lo}-{hi} characters (got {show(nonce)})")
            self._check_vehicle(inner)  # before the nonce is remembered: another vehicle's command costs no slot
            self.nonces.admit(nonce, ts, now_unix_s)
        except _Refused as r:
            raise r.stamped(usable_id(inner), known_command(inner)) from None
        return {k: v for k, v in inner.items() if k not in SIGNED_FIELDS}

    def _verified_signed_text(self, wrapper: dict[str, Any]) -> str:
        """The ``signed`` string, once its HMAC-SHA256 under the key matches (constant time)."""
        if set(wrapper) != {"signed", "hmac"}:
            extra = sorted(set(wrapper) - {"signed", "hmac"})
            detail = f"unexpected field {show(extra[0])}" if extra else "signed or hmac is missing"
            raise _Refused("auth", f"not authenticated: a command key is set, so the payload must be "
                                   f"{{\"signed\": ..., \"hmac\": ...}} and nothing else ({detail})")
        signed, mac_hex = wrapper["signed"], wrapper["hmac"]
        if not isinstance(signed, str):
            raise _Refused("auth", f"signed must be a string (the command's JSON), got {json_type(signed)}")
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
            raise _Refused("auth", f"signed: ts must be a finite number (got {show(ts)})")
        ts = float(ts)
        skew_s = abs(now_unix_s - ts)
        if not skew_s <= self.max_age_s:
            raise _Refused("auth", f"signed: ts is {fmt(skew_s)} s from this clock (at most {fmt(self.max_age_s)} s)")
        return ts

    def _check_vehicle(self, inner: dict[str, Any]) -> None:
        if "vehicle_id" not in inner:
            raise _Refused("auth", f"signed: vehicle_id is missing (a signed command must name its vehicle, "
                                   f"here {show(self.vehicle_id)})")
        if inner["vehicle_id"] != self.vehicle_id:
            raise _Refused("auth", f"signed: vehicle_id {show(inner['vehicle_id'])} is not this vehicle's "
                                   f"{show(self.vehicle_id)}")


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


def sign_command(command: dict[str, Any], key: bytes, now_unix_s: float, nonce: str | None = None, *,
                 vehicle_id: str) -> bytes:
    """A command for ``vehicle_id`` wrapped and signed as docs/mqtt.md specifies (for tests and clients)."""
    inner = dict(command)
    inner["ts"] = now_unix_s
    inner["nonce"] = nonce if nonce is not None else secrets.token_hex(16)
    inner["vehicle_id"] = vehicle_id
    signed = json.dumps(inner, allow_nan=False)
    mac_hex = hmac.new(key, signed.encode("utf-8"), hashlib.sha256).hexdigest()
    return json.dumps({"signed": signed, "hmac": mac_hex}).encode("utf-8")
