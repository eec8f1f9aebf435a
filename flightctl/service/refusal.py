"""How a live command is refused: the :class:`Refusal` an ack carries, the internal ``_Refused``
exception every check raises, and the helpers that keep each reason one safe line.

Every reason quotes untrusted input through :func:`show` (JSON-escaped, ASCII, bounded) and
passes :func:`one_line` before it leaves the checker, so an ack or a log line can never be split
or spoofed by what a sender put in a field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

# Refusal categories, in check order (``internal`` is a bug in the checker, never expected).
CATEGORIES = ("size", "json", "auth", "rate", "schema", "envelope", "state", "internal")
MAX_REASON_CHARS = 300


@dataclass(frozen=True)
class Refusal:
    """A refused payload: ``reason`` is one line saying exactly what was wrong."""

    id: str | int | None
    command: str | None
    reason: str


class _Refused(Exception):
    """Internal: one check failed. ``CommandChecker.check`` turns it into a :class:`Refusal`."""

    def __init__(self, category: str, reason: str, ident: str | int | None = None, command: str | None = None):
        super().__init__(reason)
        self.category, self.reason, self.ident, self.command = category, reason, ident, command

    def stamped(self, ident: str | int | None, command: str | None) -> "_Refused":
        """The same refusal carrying the payload's id and command, once they can be trusted."""
        return _Refused(self.category, self.reason, ident, command)


def fmt(x: float) -> str:
    return f"{x:.4g}"


def fmt_pair(value: float, limit: float) -> tuple[str, str]:
    """A value and its limit as text, with enough digits that they differ when they do."""
    a, b = fmt(value), fmt(limit)
    return (repr(float(value)), repr(float(limit))) if a == b else (a, b)


def show(value: Any, max_chars: int = 40) -> str:
    """A short, escaped rendering of untrusted input for a reason (never multi-line)."""
    try:
        text = json.dumps(value, ensure_ascii=True)
    except (TypeError, ValueError, RecursionError):
        text = ascii(value)
    return text if len(text) <= max_chars else text[: max_chars - 3] + "..."


def one_line(text: str) -> str:
    """Reasons go into one-line acks and logs: no line breaks or control characters, bounded."""
    flat = "".join(ch if ch.isprintable() else " " for ch in text)
    return flat if len(flat) <= MAX_REASON_CHARS else flat[: MAX_REASON_CHARS - 3] + "..."


def json_type(value: Any) -> str:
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
