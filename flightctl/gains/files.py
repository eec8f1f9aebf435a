"""Gains files on disk: the shipped ones (``gains/``, installed as package data), a name or a
path resolved, a TOML file read and validated, a :class:`~flightctl.gains.params.Gains` written.
"""

from __future__ import annotations

from pathlib import Path

import tomli_w

from flightctl.gains.params import Gains, GainsError
from flightctl.gains.schema import gains_from_dict, gains_to_dict
from flightctl.tomlio import read_toml


def builtin_gains_dir() -> Path:
    """Where the shipped gains files are (the repository's ``gains/``, installed as package data)."""
    import flightctl.builtin_gains as pkg

    return Path(pkg.__file__).resolve().parent


def builtin_gains_names() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in builtin_gains_dir().glob("*.toml")))


def resolve_gains(name_or_path: str | Path) -> Path:
    """A gains file given as a path (read as given) or as the name of a shipped file
    (``hexa960``, ``hexa960.toml``, or the README's ``gains/hexa960.toml`` where no such file is
    in the current directory): found from any directory. Raises :class:`GainsError`."""
    path = Path(name_or_path)
    shipped_form = len(path.parts) == 1 or (len(path.parts) == 2 and path.parts[0] == "gains")
    if path.exists() or not shipped_form:
        return path
    builtin = builtin_gains_dir() / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
    if builtin.exists():
        return builtin
    raise GainsError(f"{name_or_path}: no such gains file (give a path, or one of {', '.join(builtin_gains_names())})")


def load_gains(path: str | Path) -> Gains:
    """Read and validate a gains TOML file (a path, or a shipped file's name, see
    :func:`resolve_gains`); raises :class:`GainsError` with a one-line reason."""
    path = resolve_gains(path)
    return gains_from_dict(read_toml(path, GainsError), str(path))


def dump_gains(gains: Gains, path: str | Path, header: str = "") -> None:
    """Write ``gains`` as a TOML file (``header`` lines become leading comments)."""
    text = tomli_w.dumps(gains_to_dict(gains))
    comments = "".join(f"# {line}\n" for line in header.splitlines())
    Path(path).write_text(comments + text, encoding="utf-8")
