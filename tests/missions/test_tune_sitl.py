"""`flightctl tune` on the SITL: two vehicle files other than the default, each tuned from `gains
new` and verified; and what it refuses (a vehicle that does not hold its position, a flight with
no excitation, a fit below its bounds), with nothing written as verified.

Bounds (docs/tune.md): the figures each verified tune reported on this machine are in the note;
the assertions are the tune's own verdict (flown within 15 % of its prediction, t90 and sine
within their bounds) plus the flight time the issue allows.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flightctl.builtin_missions import builtin_path
from flightctl.mission import load_mission
from flightctl.runs import RunSpec, SitlSpec, fly_run
from flightctl.tune import fit as tfit

REPO = Path(__file__).resolve().parents[2]
PHASES_FLIGHT_LIMIT_S = 300.0  # the issue: under 5 minutes of flight (the phases; the SITL free-runs between them)


def _flightctl(*args: str, cwd: Path = REPO, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flightctl", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout_s)


@pytest.mark.sitl
@pytest.mark.parametrize("vehicle,mass_kg", [("hexa680", 2.6), ("hexa1100_heavy", 9.2)])
def test_tune_on_the_sitl_writes_verified_gains(tmp_path, vehicle, mass_kg):
    base = tmp_path / "base.toml"
    r = _flightctl("gains", "new", "--mass", f"{mass_kg:g}", "--max-distance", "1000", "--out", str(base))
    assert r.returncode == 0, r.stderr
    out = tmp_path / "tune"
    r = _flightctl("tune", "--sitl", "--vehicle", vehicle, "--seed", "2", "--takeoff", "5", "--mass", f"{mass_kg:g}",
                   "--base", str(base), "--out", str(out), "--json")
    doc = json.loads(r.stdout)
    assert r.returncode == 0 and doc["verified"], (r.returncode, doc["reason"], r.stderr[-2000:])
    assert [p["phase"] for p in doc["phases"]] == ["excitation", "doublets", "verify"]
    spans = [p["airborne_span_s"] for p in doc["phases"]]
    assert sum(b - a for a, b in spans) < PHASES_FLIGHT_LIMIT_S
    ver = doc["verification"]
    assert ver["verified"] and ver["rel_rms_diff"] <= 0.15
    # the model found is the vehicle's: the attitude loop and the dead time of a PX4-like loop, the
    # RTK solution's latency (hexa680 0.2 s, hexa1100_heavy 0.25 s)
    model = doc["fit"]["model"]
    assert 0.8 < model["k_att"] < 1.2 and 0.05 < model["t_att_s"] < 0.4 and 0.05 < model["t_delay_s"] < 0.2
    assert model["t_d_s"] == pytest.approx(0.2 if vehicle == "hexa680" else 0.25, abs=0.05)
    gains = (out / "gains.toml").read_text()
    assert gains.startswith("# VERIFIED by flightctl tune")
    assert _flightctl("design", str(out / "gains.toml"), "--json").returncode == 0
    for name in ("report.md", "report.html", "tune.json", "verification.png", "fit_excitation.png"):
        assert (out / name).stat().st_size > 0, name
    assert "## Verification" in (out / "report.md").read_text()


def _buffeting(path: Path) -> Path:
    """Wind fronts of 7 m/s from alternating sides every 1.5 s from the first OFFBOARD on: a PX4-like
    velocity loop holds 0.97 m/s RMS there (seeds 4 and 5), against 0.03 in calm air."""
    lines = ['name = "buffeting"', 'description = "7 m/s wind fronts from alternating sides every 1.5 s"']
    for i in range(12):
        lines += ["[[fault]]", 'kind = "gust_front"', f"start_s = {0.5 + 1.5 * i}", "duration_s = 1.5",
                  "speed_mps = 7.0", f"from_deg = {270 if i % 2 == 0 else 90}"]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.sitl
def test_tune_refuses_a_vehicle_that_does_not_hold_position(tmp_path):
    from sitl.runner import SitlProcess

    out = tmp_path / "tune"
    faults = _buffeting(tmp_path / "buffeting.toml")
    with SitlProcess(speed="max", lockstep=True, gcs=False, extra_args=["--faults", str(faults)],
                     lockstep_timeout_s=3.0, seed=4) as sitl:
        r = _flightctl("tune", "--connect", sitl.pymavlink_url, "--clock", "lockstep", "--takeoff", "5",
                       "--mass", "5.96", "--out", str(out), "--json")
    doc = json.loads(r.stdout)
    assert r.returncode == 6, r.stderr[-2000:]
    assert doc["reason"].startswith("the vehicle does not hold its position"), doc["reason"]
    assert "\n" not in doc["reason"]
    assert not (out / "gains.toml").exists() and not doc["verified"]
    assert [p["phase"] for p in doc["phases"]] == ["excitation", "land"]  # it took off: it lands
    assert doc["phases"][-1]["exit_code"] == 0


@pytest.fixture(scope="module")
def excitation_record(tmp_path_factory) -> Path:
    """A SITL flight of the tune's excitation, flown by the autopilot's velocity loop (as phase 1)."""
    out = tmp_path_factory.mktemp("excitation")
    spec = RunSpec(load_mission(builtin_path("tune_excitation")), REPO / "gains" / "sitl_hexa960.toml", out,
                   velocity_command=True, sitl=SitlSpec(seed=3), takeoff_alt_m=5.0)
    assert fly_run(spec)["exit_code"] == 0
    return out / "flight.csv"


def _rewrite(src: Path, dst: Path, change) -> Path:
    with open(src, newline="") as f:
        rows = list(csv.DictReader(f))
    change(rows)
    with open(dst, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return dst


@pytest.mark.sitl
def test_the_excitation_identifies_and_its_hold_passes(excitation_record):
    p = tfit.identify_phase("excitation", excitation_record, 5.96, 9.81, 50.0)
    hover = tfit.hover_check(excitation_record)
    fit = tfit.fit_phases([p], hover, tfit.hover_thrust(excitation_record))
    assert hover.ok and hover.speed_rms_mps < 0.2
    assert 0.25 < fit.hover_thrust < 0.35  # hexa960: hover command 0.30 at 5.96 kg (its vehicle file)
    assert all(a.attitude_delayed.quality.r2 > 0.95 and a.velocity.quality.r2 > 0.95 for a in p.axes)


@pytest.mark.sitl
def test_a_flight_with_no_excitation_is_refused(excitation_record, tmp_path):
    # the same flight with every setpoint and velocity held at the hover's: nothing excited
    def hover_only(rows):
        for r in rows:
            for k in ("roll_sp_rad", "pitch_sp_rad", "roll_rad", "pitch_rad"):
                r[k] = "0.001" if r[k] else r[k]
            for k in ("vn_mps", "ve_mps"):
                r[k] = "0.01" if r[k] else r[k]

    record = _rewrite(excitation_record, tmp_path / "hover.csv", hover_only)
    with pytest.raises(tfit.TuneRefused, match="no excitation to identify from") as exc:
        tfit.fit_phases([tfit.identify_phase("excitation", record, 5.96, 9.81, 50.0)])
    assert "\n" not in str(exc.value)
    # the same through `tune --log`: one line, exit 2, no gains
    r = _flightctl("tune", "--log", str(record), "--mass", "5.96", "--out", str(tmp_path / "t"))
    assert r.returncode == 2 and "no excitation to identify from" in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert not (tmp_path / "t" / "gains.toml").exists()


@pytest.mark.sitl
def test_tune_from_a_log_designs_but_does_not_call_it_verified(excitation_record, tmp_path):
    r = _flightctl("tune", "--log", str(excitation_record), "--mass", "5.96", "--out", str(tmp_path / "t"), "--json")
    doc = json.loads(r.stdout)
    assert r.returncode == 0 and not doc["verified"] and doc["reason"].startswith("no verification flight")
    assert (tmp_path / "t" / "gains.toml").read_text().startswith("# UNVERIFIED by flightctl tune")


@pytest.mark.sitl
def test_a_fit_below_its_bounds_is_refused(excitation_record, tmp_path):
    # the attitude setpoint replaced by noise of the same size: the attitude model explains nothing
    rng = np.random.default_rng(0)

    def scramble(rows):
        for r in rows:
            for k in ("roll_sp_rad", "pitch_sp_rad"):
                if r[k]:
                    r[k] = repr(float(rng.normal(0.0, 0.2)))

    record = _rewrite(excitation_record, tmp_path / "scrambled.csv", scramble)
    with pytest.raises(tfit.TuneRefused, match="explains too little"):
        tfit.fit_phases([tfit.identify_phase("excitation", record, 5.96, 9.81, 50.0)])


def test_gains_new_writes_a_file_design_accepts(tmp_path):
    out = tmp_path / "new.toml"
    r = _flightctl("gains", "new", "--mass", "3.2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "placeholder" in out.read_text()
    d = json.loads(_flightctl("design", str(out), "--json").stdout)
    assert d["authority_check"]["ok"]
    again = _flightctl("gains", "new", "--mass", "3.2", "--out", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr
    bad = _flightctl("gains", "new", "--mass", "-1", "--out", str(tmp_path / "bad.toml"))
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "mass must be" in bad.stderr
