"""Strict JSON for summaries and ``--json`` output: non-finite floats become null."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


def json_default(x: Any) -> Any:
    """json.dumps default: paths as text, numpy scalars as numbers."""
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "item"):  # numpy scalar
        return finite(x.item())
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def finite(obj: Any) -> Any:
    """Strict JSON has no NaN or Infinity: they become null (recursively)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def dumps(doc: Any, indent: int | None = 2) -> str:
    return json.dumps(finite(doc), indent=indent, default=json_default, allow_nan=False)
