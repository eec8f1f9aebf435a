"""One seed, one flight: in lockstep the whole flight (connect, arming, take-off, OFFBOARD, the
mission, the hand-back and the landing) runs on the simulated clock, so two runs of a mission with
the same seed leave the same record, row for row, in every column that is not wall time."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.sitl

# the columns measured on the wall clock or the CPU: everything else is the simulation's and ours.
# link_rtt_s too: the SITL answers a TIMESYNC sent beside a setpoint before or after it steps (which
# process runs first), so a round trip reads 0 or 20 ms; what the law does with it (link_delay_s)
# moves only in 40 ms steps and is compared
WALL_COLUMNS = {"wall_s", "tick_lateness_s", "tick_period_s", "latency_s", "cpu_s", "link_rtt_s"}


def _fly(out, seed: int) -> list[dict]:
    r = subprocess.run([sys.executable, "-m", "flightctl", "mission", "run", "steps", "--sitl", "--seed", str(seed),
                        "--out", str(out), "--json"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["exit_reason"] == "mission complete"
    with open(out / "flight.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_two_runs_of_a_seed_leave_identical_records(tmp_path):
    a, b = _fly(tmp_path / "a", 3), _fly(tmp_path / "b", 3)
    columns = [c for c in a[0] if c not in WALL_COLUMNS]
    assert {"t_s", "vehicle_time_s", "state", "mode", "vn_mps", "thrust_norm", "sigma_fwd"} <= set(columns)
    states = {r["state"] for r in a}
    assert {"connecting", "arming", "takeoff", "mission", "handing-back", "landing", "done"} <= states
    assert len(a) == len(b), (len(a), len(b))
    for k, (x, y) in enumerate(zip(a, b)):
        differ = [c for c in columns if x[c] != y[c]]
        assert not differ, f"row {k} ({x['state']}, t {x['vehicle_time_s']}): {[(c, x[c], y[c]) for c in differ[:4]]}"
    # (that another seed flies another flight: tests/sitl/test_lockstep_and_fuzz.py)
