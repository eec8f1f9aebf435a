"""What every command shares: one-line errors, JSON on stdout, human output on stderr, run folders.

Conventions (README, "Conventions"): ``--json`` prints exactly one JSON document on stdout, with
no wrapping or markup whatever the terminal; progress and tables go to stderr; every command that
writes files takes ``--out``; a run never overwrites or appends to an earlier run.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, NoReturn

import typer
from rich.console import Console

from flightctl.exits import ExitCode
from flightctl.run_dirs import make_run_dir
from flightctl.jsonio import dumps

# human output: stderr, so that stdout stays machine-readable
console = Console(stderr=True)


def fail(message: str, code: ExitCode = ExitCode.USAGE) -> NoReturn:
    """One-line error on stderr and the exit code (bad input: 2), never a traceback."""
    print(f"flightctl: error: {message}", file=sys.stderr)
    raise typer.Exit(int(code))


def print_json(doc: Any) -> None:
    """The command's one JSON document, on stdout (plain print: rich would wrap long lines)."""
    print(dumps(doc), flush=True)


def new_run_dir(out: Path | None, name: str, root: Path = Path("runs")) -> Path:
    """A fresh folder for one run: ``out`` if given (it must be new or empty), else
    ``runs/<YYYYmmdd-HHMMSS>-<name>`` (with ``-2``, ``-3`` ... if that second is taken).

    Refuses (exit 2) a non-empty ``out`` and a folder it cannot create, so that a run never
    overwrites or appends to an earlier one.
    """
    try:
        if out is not None:
            if out.exists() and (not out.is_dir() or any(out.iterdir())):
                fail(f"--out {out}: already holds an earlier run (choose a new folder)")
            out.mkdir(parents=True, exist_ok=True)
            return out
        path = make_run_dir(root, name)
        if path is None:
            fail(f"too many runs named {name} in {root} this second (choose --out)")
        return path
    except OSError as exc:
        where = out if out is not None else root
        fail(f"cannot create a run folder in {where}: {exc.strerror or exc} (give --out DIR somewhere writable)")
