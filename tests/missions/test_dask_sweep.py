"""Sweeps on a real dask.distributed cluster (a LocalCluster of two worker processes): the same
flights, the same outcomes as the local process pool for the same seeds."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from flightctl.builtin_missions import builtin_path
from flightctl.campaigns import run_specs, sweep_specs, sweep_summary
from flightctl.mission import Mission, Segment, load_mission
from flightctl.runs import SitlSpec

from ..conftest import REPO, SITL_GAINS

pytestmark = pytest.mark.sitl


def _short_mission() -> Mission:
    velocity = [s for s in load_mission(builtin_path("tracking")).segments if s.kind == "velocity"][0]
    return Mission("dask-short", (Segment("hold", 1.0), Segment("velocity", 6.0, velocity.velocity_ned_mps)))


@pytest.fixture(scope="module")
def cluster():
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


def test_a_sweep_on_dask_flies_the_same_as_the_local_pool(cluster, tmp_path):
    specs = {where: sweep_specs(_short_mission(), SITL_GAINS, tmp_path / where, [0.0, 4.86], 1, SitlSpec(seed=3))
             for where in ("pool", "dask")}
    pool = run_specs(specs["pool"], jobs=2)
    dask = run_specs(specs["dask"], dask_address=cluster.scheduler_address)
    assert [r["label"] for r in dask] == [r["label"] for r in pool] == [s.label for s in specs["dask"]]
    assert all(r["exit_code"] == 0 for r in pool + dask), [(r["label"], r["exit_reason"]) for r in pool + dask]
    for a, b in zip(pool, dask):
        # lockstep flights are not bit-reproducible (the SITL free-runs until the first setpoint, and the
        # supervisor's steps fall on the wall clock), so "the same" is within what repeated runs of one spec
        # spread over: five repeats on the local pool spread the mean |r - v| by 5.1-8.4 % (machine loaded)
        ma, mb = a["metrics"]["abs_error_mean_mps"], b["metrics"]["abs_error_mean_mps"]
        assert abs(ma - mb) <= 0.15 * max(ma, mb), (a["label"], ma, mb)
        assert a["sitl"] == b["sitl"] and a["gains"].endswith("sitl_hexa960.toml") == b["gains"].endswith(".toml")
    sp, sd = sweep_summary(pool), sweep_summary(dask)
    assert sp.keys() == sd.keys() == {"pid", "rmismc"}
    assert sp["rmismc"]["values"] == sd["rmismc"]["values"] == [0.0, 4.86]


def test_the_sweep_command_on_dask_and_the_other_sweeps(cluster, tmp_path):
    r = subprocess.run([sys.executable, "-m", "flightctl", "mission", "sweep", "model", "--values", "0.9", "--seeds", "1",
                        "--short", "--dask", cluster.scheduler_address, "--out", str(tmp_path / "model"), "--json"],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(r.stdout)
    assert doc["sweep"] == "model" and doc["flights"] == 4
    assert doc["summary"]["rmismc"]["values"] == [0.9, 1.0] and doc["summary"]["rmismc"]["pct_change"][1] == 0.0
    assert (tmp_path / "model" / "gains_k_att_x0.9.toml").exists() and (tmp_path / "model" / "sweep.png").exists()
    bad = subprocess.run([sys.executable, "-m", "flightctl", "mission", "sweep", "wind", "--values", "40"], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "wind values must be in [0, 15] m/s" in bad.stderr
