"""The velocity profiles flown on PX4: the comparison profile, the CI step test, the excitation.

Each ships as a mission file (package data, ``flightctl/builtin_missions/px4_*.toml``: `fly
--mission px4_compare` flies it too) and is read here as its document (the TOML structure of
:mod:`flightctl.mission`), so that callers can cut or extend it and write it back with
:func:`write`.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import tomli_w

from flightctl.builtin_missions import builtin_path
from flightctl.mission import Mission, mission_from_dict


def _document(name: str) -> dict:
    return tomllib.loads(builtin_path(name).read_text(encoding="utf-8"))


# 5 m/s steps on each axis, back to hover between them, a diagonal, a sine (2 m/s, 12 s), hover: 72 s
COMPARE = _document("px4_compare")
# the CI test: a 5 m/s step on each axis; the hold after it is where SIGTERM arrives
STEPS = _document("px4_steps")
# identification: velocity doublets of 1.5 to 3 m/s and a range of widths on each axis
EXCITATION = _document("px4_excitation")


def mission(doc: dict) -> Mission:
    return mission_from_dict(doc, doc.get("name", "<mission>"))


def write(doc: dict, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path
