"""Run folders: ``<root>/<YYYYmmdd-HHMMSS>-<name>[-N]/``, one per run, never reused; and the
retention a long-lived service keeps (the newest ``keep`` runs).

A run folder is finished when it holds ``run.json``; only finished runs that match the pattern are
ever deleted, oldest first, and never the one in use.
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

RUN_DIR = re.compile(r"\d{8}-\d{6}-[\w.-]+")


def make_run_dir(root: Path, name: str) -> Path | None:
    """A fresh ``root/<YYYYmmdd-HHMMSS>-<name>`` (``-2``, ``-3`` ... if that second is taken), made
    atomically, so two runs started in the same second get two folders; None after 999 tries.
    Raises OSError when ``root`` cannot be written."""
    stem = root / f"{time.strftime('%Y%m%d-%H%M%S')}-{name}"
    stem.parent.mkdir(parents=True, exist_ok=True)
    for n in range(1, 1000):
        path = stem if n == 1 else stem.with_name(f"{stem.name}-{n}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    return None


def finished_runs(root: Path) -> list[Path]:
    """The finished run folders under ``root`` (with a run.json), oldest first (by name: by time)."""
    if not root.is_dir():
        return []
    return sorted((p for p in root.iterdir() if p.is_dir() and RUN_DIR.fullmatch(p.name)
                   and (p / "run.json").is_file()), key=lambda p: p.name)


def prune(root: Path, keep: int, in_use: Path | None = None) -> list[Path]:
    """Delete the oldest finished runs beyond the newest ``keep``; the deleted folders."""
    runs = [p for p in finished_runs(root) if in_use is None or p.resolve() != in_use.resolve()]
    doomed = runs[:max(0, len(runs) - keep)]
    for path in doomed:
        shutil.rmtree(path, ignore_errors=True)
    return doomed
