"""The controller beyond the paper on the SITL (gains/sitl_hexa960_feedforward.toml): the paper's
tracking mission with and without the +4.86 kg payload against the PID, and the 180 s hover in
4 m/s wind with 1 m/s gusts (lockstep, full-length missions).

Bounds, from what was measured (the gains file's header):
- mean |r - v|: RM-ISMC 0.740-0.748 m/s nominal and 0.738-0.747 with the payload (seeds 0-15, two runs;
  0.769-0.773 / 0.770-0.776, seeds 0-7, with the collective's tilt compensation and the tilt bias learnt), PID
  0.82-0.83 nominal and 0.78-0.79 with the payload (seeds 0-3): "at or below PID's" is the issue's
  target, here with 0.03 m/s to spare;
- the payload's change of RM-ISMC's mean |r - v|: -1.30 to +0.53 % per seed (16 seeds); the same
  seed does not fly the same to the tick (one flight's chaotic differences move a seed's figure by
  about as much as another seed), so the issue's "under 1 %" is checked on the mean of four seeds (eight before):
  -0.03 % (seeds 0-7) and -0.19 % (8-15), a spread of about 0.17 % for such a mean (+0.22 %, seeds 0-7,
  with the tilt bias learnt); each seed within 2.5 %;
- hover: 0.11 m from the take-over point at most (the paper's law on sitl_hexa960: 0.14 m; the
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
PAYLOAD_CHANGE_PCT = 1.0  # the target, on the mean of SEEDS: measured -0.03 and -0.19 %
ONE_SEED_CHANGE_PCT = 2.5  # one seed: measured -1.30 to +0.53 %
SEEDS = tuple(range(4))  # RM-ISMC, both masses (eight measured; four keep CI's time: +0.14 to +0.37 % each)
PID_SEEDS = (0, 1)  # the PID beside it, both masses (seeds 0-3 measured; two of them keep CI's time)


@pytest.mark.sitl
def test_tracking_at_or_below_pid_with_and_without_payload(tmp_path):
    tracking = load_mission(builtin_path("tracking"))
    specs = [s for seed in SEEDS for s in payload_specs(tracking, GAINS, tmp_path / f"seed{seed}", SitlSpec(seed=seed),
                                                        4.86, ("rmismc", "pid") if seed in PID_SEEDS else ("rmismc",))]
    results = run_specs(specs, jobs=2)
    assert [r["exit_code"] for r in results] == [0] * len(specs), results
    changes = []
    for seed in SEEDS:
        t4 = table4([load_run(s.out_dir) for s in specs if s.out_dir.parent.name == f"seed{seed}"])
        rm = t4["rmismc"]
        heavy = {c: t4[c]["abs_error_mean_mps"] + t4[c]["d_abs_error_mean_mps"] for c in t4}
        line = (f"seed {seed}: mean |r - v| RM-ISMC {rm['abs_error_mean_mps']:.4f} / {heavy['rmismc']:.4f} m/s, "
                f"change with payload {rm['pct_abs_error_mean_mps']:+.2f} %")
        if seed in PID_SEEDS:
            pid = t4["pid"]
            print(line, f"; PID {pid['abs_error_mean_mps']:.4f} / {heavy['pid']:.4f} m/s")
            assert rm["abs_error_mean_mps"] <= pid["abs_error_mean_mps"]
            assert heavy["rmismc"] <= heavy["pid"]
        else:
            print(line)
        assert abs(rm["pct_abs_error_mean_mps"]) < ONE_SEED_CHANGE_PCT
        changes.append(rm["pct_abs_error_mean_mps"])
    mean_change = sum(changes) / len(changes)
    print(f"RM-ISMC's change with payload, mean of {len(SEEDS)} seeds: {mean_change:+.2f} %")
    assert abs(mean_change) < PAYLOAD_CHANGE_PCT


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
