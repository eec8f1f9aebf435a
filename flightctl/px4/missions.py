"""The velocity profiles flown on PX4: the comparison profile, the CI step test, the excitation.

Each is a mission document (the TOML structure of :mod:`flightctl.mission`), so it can be
written to a file for ``flightctl fly --mission`` and read back unchanged.
"""

from __future__ import annotations

from pathlib import Path

import tomli_w

from flightctl.mission import Mission, mission_from_dict

# 5 m/s steps on each axis, back to hover between them, a diagonal, a sine (2 m/s, 12 s), hover: 72 s
COMPARE = {
    "name": "px4-compare",
    "segment": [
        {"kind": "velocity", "duration_s": 8.0, "velocity_ned_mps": [5.0, 0.0]},
        {"kind": "hold", "duration_s": 6.0},
        {"kind": "velocity", "duration_s": 8.0, "velocity_ned_mps": [0.0, 5.0]},
        {"kind": "hold", "duration_s": 6.0},
        {"kind": "velocity", "duration_s": 8.0, "velocity_ned_mps": [3.5355, 3.5355]},
        {"kind": "hold", "duration_s": 6.0},
        {"kind": "sine", "duration_s": 24.0, "axis": "east", "amplitude_mps": 2.0, "period_s": 12.0},
        {"kind": "hold", "duration_s": 6.0},
    ],
}

# the CI test: a 5 m/s step on each axis; the hold after it is where SIGTERM arrives
STEPS = {
    "name": "px4-steps",
    "segment": [
        {"kind": "velocity", "duration_s": 8.0, "velocity_ned_mps": [5.0, 0.0]},
        {"kind": "hold", "duration_s": 5.0},
        {"kind": "velocity", "duration_s": 8.0, "velocity_ned_mps": [0.0, 5.0]},
        {"kind": "hold", "duration_s": 60.0},
    ],
}

# identification: velocity doublets of 1.5 to 3 m/s and a range of widths on each axis
def _doublets(axis: int) -> list[dict]:
    out = []
    for amp, width in ((3.0, 2.0), (2.0, 1.0), (3.0, 3.0), (1.5, 0.6)):
        v = [0.0, 0.0]
        v[axis] = amp
        out.append({"kind": "velocity", "duration_s": width, "velocity_ned_mps": list(v)})
        v[axis] = -amp
        out.append({"kind": "velocity", "duration_s": width, "velocity_ned_mps": list(v)})
        out.append({"kind": "hold", "duration_s": 2.0})
    return out


EXCITATION = {"name": "px4-excitation", "segment": _doublets(0) + _doublets(1)}


def mission(doc: dict) -> Mission:
    return mission_from_dict(doc, doc.get("name", "<mission>"))


def write(doc: dict, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path
