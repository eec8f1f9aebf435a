"""The first two checks on a command payload: its size and UTF-8, then strict JSON.

In order: the payload must be bytes of at most ``max_payload_bytes`` (checked before anything is
parsed, so nothing large ever is), valid UTF-8, and one JSON object under stricter rules than
Python's reader: no ``NaN``/``Infinity`` (nor ``1e999``, which overflows to one), no integer too
large for a double, no duplicate field, at most :data:`MAX_JSON_DEPTH` levels deep. Each failure
raises ``_Refused`` (category ``size`` or ``json``).
"""

from __future__ import annotations

import json
import math
from typing import Any

from flightctl.service.refusal import _Refused, json_type, show

MAX_JSON_DEPTH = 32  # a mission inline is 5 deep; anything far deeper is an attack, not a command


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
                raise _Refused("json", f"duplicate field {show(key)}")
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
        raise _Refused("json", f"{what} must be a JSON object (got {json_type(value)})")
    _check_depth(value)
    return value


def decode_payload(payload: Any, max_payload_bytes: int) -> str:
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
