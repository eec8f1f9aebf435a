"""Reading a TOML file the user named, every failure one line: the gains, mission and service files' reader."""

from __future__ import annotations

import tomllib
from pathlib import Path


def read_toml(path: Path, error: type[Exception]) -> dict:
    """The parsed document of ``path``; ``error(f"{path}: ...")``, one line, when it is missing,
    unreadable, not UTF-8 or not TOML."""
    src = str(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise error(f"{src}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{src}: cannot read ({getattr(exc, 'strerror', None) or exc.__class__.__name__})") from None
    try:
        return tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, and an integer past Python's 4300-digit limit
        raise error(f"{src}: not valid TOML ({exc})") from None
    except RecursionError:  # arrays or inline tables nested hundreds deep
        raise error(f"{src}: not valid TOML (nested too deeply)") from None
