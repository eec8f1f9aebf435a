"""The vertical axis on the SITL: the paper's tracking mission, without and with the +4.86 kg payload,
with the vertical RM-ISMC against the altitude PI (RM-ISMC horizontally in both), and the vertical
model identified from one of those records (`flightctl identify --axis z`: the take-off's climb
and the altitude hold's corrections excite it).

Measured (seeds 1, one flight each): altitude RMS / worst deviation from the take-over height,
vertical RM-ISMC 0.019-0.025 / 0.055-0.078 m, PI 0.021-0.024 / 0.057-0.081 m (before the collective's
tilt compensation used the attitude the vehicle will have, both 0.045-0.049 / 0.20-0.23 m).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightctl.builtin_missions import builtin_path
from flightctl.campaigns import payload_specs, run_specs
from flightctl.gains import VerticalParams, dump_gains, load_gains
from flightctl.mission import load_mission
from flightctl.run_metrics import load_mission_rows
from flightctl.runs import SitlSpec

WORST_M = 0.15  # measured 0.055-0.081 m
RMS_M = 0.045  # measured 0.019-0.025 m


def altitude_figures(record: Path) -> tuple[float, float]:
    d = load_mission_rows(record)
    dev = -d["z_m"] + d["z_m"][0]
    return float(np.sqrt(np.mean(dev ** 2))), float(np.max(np.abs(dev)))


@pytest.mark.sitl
def test_tracking_holds_altitude_with_the_vertical_rmismc_and_the_pi(tmp_path):
    base = load_gains("sitl_hexa960_feedforward")
    tracking = load_mission(builtin_path("tracking"))
    specs = []
    for law in ("rmismc", "pi"):
        path = tmp_path / f"vertical_{law}.toml"
        dump_gains(dataclasses.replace(base, vertical=VerticalParams(controller=law)), path)
        specs += payload_specs(tracking, path, tmp_path / law, SitlSpec(seed=1), 4.86, ("rmismc",))
    results = run_specs(specs, jobs=2)
    assert [r["exit_code"] for r in results] == [0] * len(specs), results
    figures = {}
    for spec in specs:
        rms, worst = altitude_figures(spec.out_dir / "flight.csv")
        figures[f"{spec.gains.stem} {spec.label}"] = (round(rms, 3), round(worst, 3))
        assert rms < RMS_M and worst < WORST_M, (spec.label, rms, worst)
    print(figures)
    rm = [v for k, v in figures.items() if "vertical_rmismc" in k]
    pi = [v for k, v in figures.items() if "vertical_pi" in k]
    assert np.mean([r for r, _ in rm]) <= np.mean([r for r, _ in pi]) + 0.01, figures

    # the vertical model from the RM-ISMC flight's record (the SITL: thrust linear in the command,
    # 0.06 s motor lag, RTK 0.2 s late, vertical drag 0.5 N/(m/s) + quadratic at 5.96 kg)
    out = tmp_path / "identified.toml"
    run = subprocess.run([sys.executable, "-m", "flightctl", "identify", str(specs[0].out_dir / "flight.csv"),
                          "--axis", "z", "--gains", str(tmp_path / "vertical_rmismc.toml"), "--out", str(out),
                          "--json"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    fit = json.loads(run.stdout)["vertical"]
    print(fit)
    assert fit["r2"] > 0.85  # measured 0.93-0.96
    assert 0.85 < fit["k_thrust"] < 1.35  # measured 1.09-1.17
    assert 0.02 < fit["t_thrust_s"] + fit["t_delay_s"] < 0.3  # measured 0.06-0.14 s (the split is not determined)
    identified = load_gains(out)
    assert identified.vertical.controller == "rmismc" and identified.vertical.k_thrust == pytest.approx(fit["k_thrust"])
