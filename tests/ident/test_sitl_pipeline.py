"""The paper's step 1 on our own SITL: fly, identify from the flight record, compare with the
SITL's direct step response, design from the fit and fly the tracking mission with it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from flightctl.builtin_missions import builtin_path
from flightctl.mission import Mission, load_mission
from flightctl.runs import RunSpec, SitlSpec, fly_run

REPO = Path(__file__).resolve().parents[2]
SITL_GAINS = REPO / "gains" / "sitl_hexa960.toml"

pytestmark = pytest.mark.sitl


def test_identify_sitl_record_then_fly_the_fitted_design(tmp_path):
    from sitl.physics.ident import fit_roll_model
    from sitl.autopilot.vehicle import Vehicle

    truth = fit_roll_model(Vehicle.from_file(seed=1))  # the SITL's own 10 deg roll step at 5.96 kg

    # excitation: 5 m/s steps on both axes, flown by flightctl (the controller makes the doublets)
    steps = load_mission(builtin_path("steps"))
    fly_run(RunSpec(steps, SITL_GAINS, tmp_path / "excite", sitl=SitlSpec(seed=3)))
    fitted = tmp_path / "fitted.toml"
    r = subprocess.run([sys.executable, "-m", "flightctl", "identify", tmp_path / "excite" / "flight.csv",
                        "--gains", SITL_GAINS, "--out", fitted, "--json"], capture_output=True, text=True,
                       cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    model = json.loads(r.stdout)["model"]
    print(f"SITL step response K {truth['k_att']:.3f} T {truth['t_att_s']:.3f} s; "
          f"identified from the flight record K {model['k_att']:.3f} T {model['t_att_s']:.3f} s, "
          f"c_v {model['c_v']:.3f}, t_d {model['t_d_s']:.3f} s")
    assert model["k_att"] == pytest.approx(truth["k_att"], rel=0.10)
    assert model["t_att_s"] == pytest.approx(truth["t_att_s"], rel=0.10)

    # the tracking mission (shortened: sine and both 6.25 m/s steps) with each design
    tracking = load_mission(builtin_path("tracking"))
    short = Mission("tracking-short", tracking.segments[1:6])
    results = {}
    for name, gains in (("nominal", SITL_GAINS), ("fitted", fitted)):
        s = fly_run(RunSpec(short, gains, tmp_path / name, sitl=SitlSpec(seed=4)))
        assert s["exit_code"] == 0, s["exit_reason"]
        results[name] = s["metrics"]
    print({k: (round(v["abs_error_mean_mps"], 4), [round(x["steady_rms_mps"], 3) for x in v["steps"]])
           for k, v in results.items()})
    nominal, fit = results["nominal"], results["fitted"]
    assert fit["abs_error_mean_mps"] <= 1.1 * nominal["abs_error_mean_mps"]
    assert max(x["steady_rms_mps"] for x in fit["steps"] if x["step_mps"] > 1) < 0.15
