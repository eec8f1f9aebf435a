"""The soak: 5 minutes of simulated flight (the CI version; scripts/bench_soak.py flies the hour)
with random commands and random survivable faults, zero invariant violations; and the invariant
checks themselves catch what they are for."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from flightctl.runtime.record import COLUMNS
from flightctl.soak import check_flight, check_record, random_faults

from ..conftest import REPO


@pytest.mark.sitl
def test_five_minutes_of_random_targets_and_faults_break_no_invariant(tmp_path):
    r = subprocess.run([sys.executable, "-m", "flightctl", "soak", "--minutes", "5", "--seed", "1", "--out",
                        str(tmp_path / "soak"), "--json"], cwd=REPO, capture_output=True, text=True, timeout=900)
    doc = json.loads(r.stdout)
    print({k: doc[k] for k in ("mission_s", "ticks", "violations")}, [(f["exit_reason"], f["faults"]) for f in doc["flights"]])
    assert r.returncode == 0 and doc["violations"] == 0, doc["first_violations"]
    assert doc["mission_s"] >= 299.0 and doc["ticks"] >= 15_000
    assert sum(f["commands"]["accepted"] for f in doc["flights"]) >= 20  # it really was driven
    assert sum(f["faults"] for f in doc["flights"]) >= 3  # and faulted


def _write(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, restval="")
        w.writeheader()
        for r in rows:
            w.writerow(r)


def _row(k, **kw):
    base = {"t_s": 10 + 0.02 * k, "wall_s": 100 + 0.001 * k, "vehicle_time_s": f"{10 + 0.02 * k:.3f}", "state": "mission",
            "sent": 1, "roll_sp_rad": 0.0, "pitch_sp_rad": 0.0, "skipped_periods": 0, "vn_mps": 1.0}
    base.update(kw)
    return base


@pytest.mark.parametrize("broken,needle", [
    ({5: {"vn_mps": "nan"}}, "vn_mps = nan"),
    ({5: {"roll_sp_rad": 0.6}}, "above 0.5"),
    ({5: {"roll_sp_rad": 0.3}}, "moved 0.3000 rad in one tick"),
    ({5: {"wall_s": 100.0}}, "wall time not increasing"),
    ({5: {"t_s": 1.0}}, "time went back"),
])
def test_each_invariant_catches_its_violation(tmp_path, broken, needle):
    rows = [_row(k, **broken.get(k, {})) for k in range(10)]
    (tmp_path / "run").mkdir()
    _write(tmp_path / "run" / "flight.csv", rows)
    found = check_record(tmp_path / "run" / "flight.csv", 0.5, 4.0)
    assert any(needle in v for v in found), found
    rows = [_row(k) for k in range(10)]
    _write(tmp_path / "run" / "flight.csv", rows)
    assert check_record(tmp_path / "run" / "flight.csv", 0.5, 4.0) == []


def test_a_skipped_period_must_be_counted(tmp_path):
    (tmp_path / "run").mkdir()
    rows = [_row(k) for k in range(5)] + [_row(k + 1) for k in range(5, 10)]  # one period without a tick
    _write(tmp_path / "run" / "flight.csv", rows)
    assert any("1 periods of vehicle time without a tick, 0 counted" in v
               for v in check_record(tmp_path / "run" / "flight.csv", 0.5, 4.0))
    rows = [_row(k) for k in range(5)] + [_row(k + 1, skipped_periods=1) for k in range(5, 10)]
    _write(tmp_path / "run" / "flight.csv", rows)
    assert check_record(tmp_path / "run" / "flight.csv", 0.5, 4.0) == []


def test_a_flight_on_a_forbidden_edge_or_crashed_is_a_violation():
    ok = {"exit_status": "MISSION_COMPLETE", "exit_reason": "", "transitions": [[1.0, "connecting", "arming"]]}
    assert check_flight(ok) == []
    assert check_flight({**ok, "transitions": [[1.0, "mission", "arming"]]})
    assert check_flight({**ok, "exit_status": "INTERNAL_ERROR"})


def test_random_faults_are_valid_scenarios(tmp_path):
    import random

    import tomli_w

    from sitl.faults.scenario import load_scenario

    for seed in range(20):
        path = tmp_path / f"s{seed}.toml"
        path.write_text(tomli_w.dumps(random_faults(random.Random(seed), 3600.0)))
        assert len(load_scenario(path).faults) > 50
