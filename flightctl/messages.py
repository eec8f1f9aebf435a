"""How a value or a key read from a user's file is shown in a one-line error message."""

from __future__ import annotations

from typing import Any


def show_key(key: str) -> str:
    """A key of the file as a one-line message can show it (TOML's quoted keys may hold line breaks)."""
    return key if key.isprintable() else repr(key)


def show_value(value: Any) -> str:
    """``repr`` for a message: Python refuses to print an integer of more than 4300 digits
    (a TOML hex literal can be one)."""
    try:
        return repr(value)
    except ValueError:
        return "an integer too long to print"
