#!/usr/bin/env python3
"""The soak at full length: an hour of simulated mission (random commands, random survivable
faults, lockstep), the invariants checked on every tick; CI flies the 5-minute version."""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
MINUTES = float(os.environ.get("BENCH_SOAK_MINUTES", "60"))


def run() -> dict:
    from flightctl.soak import soak

    with tempfile.TemporaryDirectory(prefix="bench_soak.") as tmp:
        t0 = time.monotonic()
        result = soak(MINUTES, int(os.environ.get("BENCH_SOAK_SEED", "7")), Path(tmp))
        wall = time.monotonic() - t0
    return {"minutes": MINUTES, "mission_s": round(result["mission_s"], 1), "ticks": result["ticks"],
            "flights": len(result["flights"]), "violations": result["violations"],
            "first_violations": result["first_violations"], "wall_s": round(wall, 1),
            "exits": [f["exit_reason"] for f in result["flights"]],
            "faults": sum(f["faults"] for f in result["flights"]),
            "commands": sum(f["commands"]["commands"] for f in result["flights"])}


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
