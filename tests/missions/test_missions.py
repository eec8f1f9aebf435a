"""Short versions of each mission, end to end against the SITL (lockstep), and their reports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from flightctl.builtin_missions import NAMES, builtin_path
from flightctl.campaigns import parse_range, payload_specs, run_specs
from flightctl.mission import Mission, Segment, load_mission
from flightctl.report import load_run, table4, write_report
from flightctl.runs import SitlSpec

REPO = Path(__file__).resolve().parents[2]
SITL_GAINS = REPO / "gains" / "sitl_hexa960.toml"


def flightctl(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "flightctl", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def test_builtin_missions_load():
    assert {"tracking", "hover", "steps"} <= set(NAMES)
    tracking = load_mission(builtin_path("tracking"))
    speeds = [abs(s.velocity_ned_mps[1]) for s in tracking.segments if s.kind == "velocity"]
    assert speeds == [6.25, 6.25] and any(s.kind == "sine" for s in tracking.segments)
    hover = load_mission(builtin_path("hover"))
    assert hover.duration_s >= 180 and hover.segments[0].kind == "position"


def test_bad_mission_file_one_line_error(tmp_path):
    bad = tmp_path / "m.toml"
    bad.write_text('[[segment]]\nkind = "velocity"\nduration_s = 5\nvelocity_ned_mps = [99, 0]\n')
    r = flightctl("mission", "run", bad, "--sitl")
    assert r.returncode == 2 and "segment 1 velocity_ned_mps must be in" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = flightctl("mission", "run", "nowhere", "--sitl")
    assert r.returncode == 2 and "no mission 'nowhere'" in r.stderr
    r = flightctl("report", tmp_path)
    assert r.returncode == 2 and "not a run folder" in r.stderr


def _reference_shortfall_rms(step_mps: float, t_from_s: float, t_to_s: float) -> float:
    """RMS of (target - reference velocity) over [t_from, t_to] after a step, at the SITL gains' loop rate."""
    import numpy as np

    from flightctl.design import design
    from flightctl.gains import load_gains

    d = design(load_gains(SITL_GAINS))
    x, errs = np.zeros(3), []
    for k in range(1, int(round(t_to_s / d.dt_s)) + 1):
        x = d.reference.phi_m @ x + d.reference.gamma_m[:, 0] * step_mps
        if k * d.dt_s >= t_from_s:
            errs.append(step_mps - x[2])
    return float(np.sqrt(np.mean(np.square(errs))))


@pytest.mark.sitl
def test_short_tracking_with_cg_offset_leaves_a_run_folder(tmp_path):
    m = tmp_path / "short.toml"
    m.write_text("""name = "tracking-short"
[[segment]]
kind = "sine"
duration_s = 6
axis = "east"
amplitude_mps = 2.0
period_s = 6.0
[[segment]]
kind = "velocity"
duration_s = 8
velocity_ned_mps = [0.0, 4.0]
[[segment]]
kind = "hold"
duration_s = 5
""")
    out = tmp_path / "run"
    r = flightctl("mission", "run", m, "--sitl", "--cg-offset", "0,0.04,0", "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    for name in ("flight.csv", "flight.tlog", "run.json", "report.md", "report.html", "tracks.png"):
        assert (out / name).stat().st_size > 100, name
    run = json.loads((out / "run.json").read_text())
    assert run["sitl"]["cg_offset_m"] == [0.0, 0.04, 0.0] and run["exit_reason"] == "mission complete"
    steps = [s for s in run["metrics"]["steps"] if s["step_mps"] > 1]
    # "steady" is the last 2 s of the 8 s step. The bound: what the reference model itself still lacks
    # there (RM-ISMC follows the reference, not the raw target), plus 0.1 m/s for tracking it under the
    # CG offset and the SITL's 0.02 m/s RTK noise. Ten runs measured 0.034-0.050 m/s (with a 6 s step,
    # where the reference alone lacks 0.07 m/s, they spread over 0.144-0.164 and a fixed 0.15 failed).
    bound = _reference_shortfall_rms(4.0, 6.0, 8.0) + 0.10
    assert steps and steps[0]["steady_rms_mps"] < bound, (steps[0], bound)


@pytest.mark.sitl
def test_short_hover_in_gusts_holds_the_point(tmp_path):
    m = tmp_path / "hover.toml"
    m.write_text('name = "hover"\n[[segment]]\nkind = "position"\nduration_s = 40\nposition_ned_m = [0.0, 0.0]\n')
    out = tmp_path / "run"
    r = flightctl("mission", "run", m, "--sitl", "--wind", "4,1", "--seed", "2", "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    from flightctl.report import position_error_stats

    stats = position_error_stats(load_run(out))
    print("hover 40 s in 4 m/s + 1 m/s gusts:", stats)
    assert stats["max_after_10s_m"] < 0.5
    assert "Hover: distance from the take-over point" in (out / "report.md").read_text()


@pytest.mark.sitl
def test_short_payload_campaign_table4(tmp_path):
    tracking = load_mission(builtin_path("tracking"))
    short = Mission("tracking-short", (Segment("hold", 2.0),) + tuple(s for s in tracking.segments if s.kind == "velocity"))
    specs = payload_specs(short, SITL_GAINS, tmp_path, SitlSpec(), 4.86)
    results = run_specs(specs, jobs=2)
    assert [r["exit_code"] for r in results] == [0, 0, 0, 0]
    t4 = table4([load_run(s.out_dir) for s in specs])
    print("short payload Table 4:", json.dumps(t4, indent=1))
    assert set(t4) == {"pid", "rmismc"}
    assert abs(t4["rmismc"]["pct_abs_error_mean_mps"]) < 10.0
    report = write_report([s.out_dir for s in specs], tmp_path / "report")
    assert "Table 4" in report.read_text()


@pytest.mark.sitl
def test_sweep_and_demo_commands(tmp_path):
    r = flightctl("mission", "sweep", "payload", "--payload", "4.86", "--seeds", "1", "--jobs", "2", "--short",
                  "--out", tmp_path / "sweep")
    assert r.returncode == 0, r.stdout + r.stderr
    summary = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert summary["pid"]["payload_kg"] == [0.0, 4.86] and summary["rmismc"]["pct_change"][1] is not None
    assert (tmp_path / "sweep" / "sweep.png").stat().st_size > 10_000
    assert parse_range("0:6:0.5")[-1] == 6.0 and len(parse_range("0:6:0.5")) == 13
    with pytest.raises(ValueError):
        parse_range("6:0:1")
