#!/usr/bin/env python3
"""Sweep throughput: SITL flights per minute on the local process pool and on dask.distributed
(a LocalCluster of 1 and of 2 worker processes), the same short flights each time."""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
FLIGHTS = int(os.environ.get("BENCH_SWEEP_FLIGHTS", "8"))


def _specs(out: Path):
    from flightctl.builtin_missions import builtin_path
    from flightctl.campaigns import sweep_specs
    from flightctl.mission import Mission, Segment, load_mission
    from flightctl.runs import SitlSpec

    velocity = [s for s in load_mission(builtin_path("tracking")).segments if s.kind == "velocity"][0]
    mission = Mission("bench-short", (Segment("hold", 1.0), Segment("velocity", 6.0, velocity.velocity_ned_mps)))
    seeds = max(1, FLIGHTS // 4)  # 2 payloads x 2 controllers per seed
    return sweep_specs(mission, REPO / "gains" / "sitl_hexa960.toml", out, [0.0, 4.86], seeds, SitlSpec())


def _timed(run) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        specs = _specs(Path(tmp))
        t0 = time.monotonic()
        results = run(specs)
        wall = time.monotonic() - t0
    return {"flights": len(results), "failed": sum(r["exit_code"] != 0 for r in results), "wall_s": round(wall, 1),
            "flights_per_min": round(60.0 * len(results) / wall, 2)}


def run() -> dict:
    from dask.distributed import LocalCluster

    from flightctl.campaigns import run_specs

    out = {"cpus": os.cpu_count(), "local_pool_2_jobs": _timed(lambda s: run_specs(s, jobs=2))}
    for workers in (1, 2):
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as c:
            out[f"dask_{workers}_workers"] = _timed(lambda s: run_specs(s, dask_address=c.scheduler_address))
    one, two = out["dask_1_workers"]["flights_per_min"], out["dask_2_workers"]["flights_per_min"]
    out["dask_2_over_1"] = round(two / one, 2) if one else None
    out["note"] = ("each flight is two processes (flightctl and its SITL, ~1 core between them in lockstep): "
                   "2 workers on a 2-core machine share the cores with the scheduler")
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
