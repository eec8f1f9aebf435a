"""The paper's flight experiments (section 4.4) as mission files shipped with flightctl."""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
NAMES = tuple(sorted(p.stem for p in HERE.glob("*.toml")))


def builtin_path(name: str) -> Path | None:
    """The packaged mission file called ``name`` (e.g. ``tracking``), or None."""
    p = HERE / f"{name}.toml"
    return p if p.exists() else None
