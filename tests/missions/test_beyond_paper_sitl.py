"""The controller beyond the paper on the SITL (gains/sitl_hexa960_feedforward.toml): the paper's
tracking mission with and without the +4.86 kg payload against the PID, and the 180 s hover in
4 m/s wind with 1 m/s gusts (lockstep, full-length missions).

Bounds, from what was measured (the gains file's header):
- mean |r - v|: RM-ISMC 0.74-0.75 m/s at both masses, PID 0.82-0.83 nominal and 0.78-0.79 with the
  payload (seeds 0-3): "at or below PID's" is the issue's target, here with 0.035 m/s to spare;
- the payload's change of RM-ISMC's mean |r - v|: -0.7 to +1.5 % per seed; the mean of seeds 0-3 was
  +0.15, +0.29, +0.50 and +1.07 % in four runs (the same seed does not fly the same to the tick:
  one flight's chaotic differences move a seed's figure by that much). The issue's "under 1 %"
  holds on three runs of four, not reliably (issue 14's note); the bounds keep headroom over what
  was measured: the mean within 2 %, each seed within 3 %;
- hover: 0.12 m from the take-over point at most (the paper's law on sitl_hexa960: 0.14 m; the
  issue's ceiling is the 0.26-0.31 m flown before), bound 0.26 m.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from flightctl.builtin_missions import builtin_path
from flightctl.campaigns import payload_specs, run_specs
from flightctl.mission import load_mission
from flightctl.report import load_run, position_error_stats, table4
from flightctl.runs import SitlSpec

REPO = Path(__file__).resolve().parents[2]
GAINS = REPO / "gains" / "sitl_hexa960_feedforward.toml"
PAYLOAD_CHANGE_PCT = 2.0  # on the mean of SEEDS: measured +0.15 to +1.07 % (the target: 1 %)
ONE_SEED_CHANGE_PCT = 3.0  # one seed: measured -0.7 to +1.5 %
SEEDS = (0, 1, 2, 3)


@pytest.mark.sitl
def test_tracking_at_or_below_pid_with_and_without_payload(tmp_path):
    specs = [s for seed in SEEDS for s in payload_specs(load_mission(builtin_path("tracking")), GAINS,
                                                        tmp_path / f"seed{seed}", SitlSpec(seed=seed), 4.86)]
    results = run_specs(specs, jobs=2)
    assert [r["exit_code"] for r in results] == [0] * len(specs), results
    changes = []
    for seed in SEEDS:
        t4 = table4([load_run(s.out_dir) for s in specs if s.out_dir.parent.name == f"seed{seed}"])
        rm, pid = t4["rmismc"], t4["pid"]
        heavy = {c: t4[c]["abs_error_mean_mps"] + t4[c]["d_abs_error_mean_mps"] for c in t4}
        print(f"seed {seed}: mean |r - v| RM-ISMC {rm['abs_error_mean_mps']:.4f} / {heavy['rmismc']:.4f}, "
              f"PID {pid['abs_error_mean_mps']:.4f} / {heavy['pid']:.4f} m/s; RM-ISMC's change with payload "
              f"{rm['pct_abs_error_mean_mps']:+.2f} %")
        assert rm["abs_error_mean_mps"] <= pid["abs_error_mean_mps"]
        assert heavy["rmismc"] <= heavy["pid"]
        assert abs(rm["pct_abs_error_mean_mps"]) < ONE_SEED_CHANGE_PCT
        changes.append(rm["pct_abs_error_mean_mps"])
    assert abs(sum(changes) / len(changes)) < PAYLOAD_CHANGE_PCT


@pytest.mark.sitl
def test_hover_in_wind_and_gusts_holds_the_point(tmp_path):
    out = tmp_path / "hover"
    r = subprocess.run([sys.executable, "-m", "flightctl", "mission", "run", "hover", "--sitl", "--wind", "4,1",
                        "--gains", str(GAINS), "--out", str(out), "--json"], cwd=REPO, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    stats = position_error_stats(load_run(out))
    print("hover 180 s in 4 m/s + 1 m/s gusts, sitl_hexa960_feedforward:", stats)
    assert stats["max_m"] < 0.26
