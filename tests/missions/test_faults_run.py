"""`flightctl faults run --all`: every shipped scenario with RM-ISMC and PID on the SITL (lockstep),
the controller beyond the paper (`sitl_hexa960_feedforward`), the report, and what the issues ask
of the flights: every one ends safe with a complete record; a 2 s RTK dropout in cruise is ridden
through; a motor out ends upright in a hold; the tracking mission completes through 30 % loss and
50 +- 20 ms latency, with its error growth reported; and in no scenario does RM-ISMC's error grow
more than PID's plus 5 points (issue 21)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from ..conftest import REPO

pytestmark = pytest.mark.sitl


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "all"
    r = subprocess.run([sys.executable, "-m", "flightctl", "faults", "run", "--all", "--jobs", "2", "--gains",
                        "sitl_hexa960_feedforward", "--out", str(out), "--json"], cwd=REPO, capture_output=True, text=True,
                       timeout=1200)
    doc = json.loads(r.stdout)
    return r, doc, out


def _flight(doc, scenario, controller):
    (o,) = [o for o in doc["flights"] if o["scenario"] == scenario and o["controller"] == controller]
    return o


def test_every_scenario_with_both_controllers_ends_safe_with_a_complete_record(report):
    r, doc, out = report
    from flightctl.fault_campaign import builtin_faults_dir

    scenarios = {p.stem for p in builtin_faults_dir().glob("*.toml")}
    flown = {(o["scenario"], o["controller"]) for o in doc["flights"]}
    assert {(s, c) for s in scenarios for c in ("rmismc", "pid")} <= flown
    assert doc["unsafe"] == [] and r.returncode == 0, (doc["unsafe"], r.stderr[-2000:])
    for o in doc["flights"]:
        assert o["safe"] and o["record_complete"], o
        assert o["after"]["max_tilt_rad"] < 1.0 and o["exit_status"] not in ("INTERNAL_ERROR", "NOT_FLOWN"), o
        # every fault that started is in the run's log, in the vehicle's time
        assert all(e["event"] in ("start", "end") and e["t_s"] > 0 for e in o["faults"])
    md = (out / "faults.md").read_text()
    assert all(f"| {s} | rmismc |" in md and f"| {s} | pid |" in md for s in scenarios)
    assert (out / "faults.html").stat().st_size > 1000 and (out / "faults.png").stat().st_size > 20_000


def test_an_rtk_dropout_in_cruise_is_ridden_through(report):
    _, doc, _ = report
    for ctl in ("rmismc", "pid"):
        o = _flight(doc, "rtk-dropout-2s", ctl)
        assert o["exit_reason"] == "mission complete" and o["max_velocity_error_in_fault_mps"] < 0.5, o
        assert {e["kind"] for e in o["faults"]} == {"rtk_dropout"}


def test_a_motor_out_in_cruise_ends_upright_in_a_hold_or_landing(report):
    _, doc, _ = report
    for ctl in ("rmismc", "pid"):
        o = _flight(doc, "motor-dead-3s", ctl)
        assert o["after"]["mode"] in ("AUTO.LOITER", "AUTO.LAND") or o["after"]["landed"], o
        assert o["after"]["max_tilt_rad"] < 1.0 and o["safe"], o


def test_tracking_through_a_bad_radio_completes_and_its_error_growth_is_reported(report):
    _, doc, out = report
    o = _flight(doc, "link-loss30-latency50", "rmismc")
    assert o["exit_reason"] == "mission complete" and o["mission"] == "tracking", o
    assert o["baseline_abs_error_mean_mps"] and o["error_growth_pct"] is not None
    print(f"tracking at 30 % loss, 50 +- 20 ms: mean |r - v| {o['abs_error_mean_mps']:.3f} m/s vs "
          f"{o['baseline_abs_error_mean_mps']:.3f} without faults ({o['error_growth_pct']:+.1f} %)")
    assert f"| link-loss30-latency50 | rmismc | 0 | mission complete | {o['abs_error_mean_mps']:.2f} |" in \
        (out / "faults.md").read_text()


def test_rmismc_error_grows_no_more_than_pids_plus_five_points_in_any_scenario(report):
    """Measured (seeds 0-3): the largest excess 3.1 points (rtk-jump), 1.8 with the link's delay
    (150 +- 50 ms), 0.9 through 30 % loss and 50 +- 20 ms (before RM-ISMC flew the link's first 0.16 s
    unpredicted: 5.8-6.3)."""
    _, doc, _ = report
    by = {(o["scenario"], o["controller"]): o for o in doc["flights"]}
    over = {}
    for (scenario, controller), o in by.items():
        if controller != "rmismc" or o["error_growth_pct"] is None:
            continue
        pid = by[(scenario, "pid")]["error_growth_pct"]
        if pid is not None and o["error_growth_pct"] > pid + 5.0:
            over[scenario] = (round(o["error_growth_pct"], 1), round(pid, 1))
    assert not over, over


def test_a_bad_scenario_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[fault]]\nkind = "loss"\nstart_s = 1\nduration_s = 2\nfraction = 1.5\n')
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "flightctl", "faults", "run", str(bad), "--out", str(out)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "fraction" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()  # refused before a run folder was made
