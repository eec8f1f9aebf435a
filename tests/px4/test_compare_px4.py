"""`flightctl compare --px4` end to end on a short profile: RM-ISMC and PX4's own velocity loop,
each on a fresh PX4, table, plots, markdown report and JSON in the out dir."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from pyulog import ULog

from flightctl.px4 import missions
from flightctl.px4.sitl import instance_free

from .conftest import REPO, SPEED, pick_instance


def test_compare_command_short_profile(px4_source, tmp_path):
    mission = missions.write({"name": "short", "segment": [
        {"kind": "velocity", "duration_s": 7.0, "velocity_ned_mps": [0.0, 5.0]}, {"kind": "hold", "duration_s": 3.0}]},
        tmp_path / "short.toml")
    out = tmp_path / "cmp"
    instance = pick_instance()
    proc = subprocess.run([sys.executable, "-m", "flightctl", "compare", "--px4", "--mission", str(mission), "--mass", "0",
                           "--controllers", "rmismc,px4", "--out", str(out), "--instance", str(instance),
                           "--speed", f"{SPEED:g}", "--px4-param", "EKF2_GYR_NOISE=0.05"], cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "RM-ISMC" in proc.stderr and "PX4 velocity" in proc.stderr and proc.stdout == ""  # tables: stderr
    for name in ("report.md", "compare.json", "figures.png", "velocity_m1kg.png", "mission.toml"):
        assert (out / name).stat().st_size > 0, name
    res = json.loads((out / "compare.json").read_text())
    runs = res["runs"]["m1kg"]
    assert set(runs) == {"rmismc", "px4"}
    assert json.loads((out / "m1kg" / "px4" / "run.json").read_text())["controller"] == "px4-velocity"
    for ctl, r in runs.items():
        assert r["exit_code"] == 0, (ctl, r["exit_reason"])
        assert r["steps"] and r["steps"][0]["target_ned_mps"] == [0.0, 5.0]
        # PX4 SIH's ground truth from the flight's ULog: the figures on the true velocity are there
        assert 0.0 < r["ekf_error_rms_mps"] < 2.0 and 0.0 < r["true_steady_rms_mps"] < 5.0, r
        assert 0.0 < r["ekf_steady_floor_mps"] < 2.0, r  # what a vehicle exactly on target would show
    assert runs["rmismc"]["t90_s"] < 5.0
    # --px4-param boots every PX4 with it: PX4's own ULog says so (its default is 0.015)
    assert res["px4_params"] == {"EKF2_GYR_NOISE": 0.05}
    for ctl in runs:
        ulogs = json.loads((out / "m1kg" / ctl / "run.json").read_text())["ulogs"]
        assert ulogs and ULog(ulogs[-1], ["vehicle_status"]).initial_parameters["EKF2_GYR_NOISE"] == pytest.approx(0.05)
    assert "## Verdict" in (out / "report.md").read_text()
    assert instance_free(instance), "every PX4 the comparison started is stopped"
