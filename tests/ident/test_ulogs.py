"""Identification on the real PX4 logs in ../shared/ulogs (skipped when they are absent)."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flightctl.gains import load_gains
from flightctl.ident.identify import identify_axis
from flightctl.ident.logs import LogError, read_flight

from .conftest import BENCH, GAINS, IRIS, QUADX, X500, ulog_path


@lru_cache(maxsize=None)
def _flight(name: str):
    return read_flight(ulog_path(name))


def _one_line_error(res, needle: str) -> None:
    assert res.exit_code == 2, res.output
    # warnings (and the table of what was fitted, human output on stderr) may come first; the error
    # itself is exactly one line, the last
    lines = res.stderr.splitlines()
    errors = [line for line in lines if line.startswith("flightctl: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0] and needle in errors[0], res.stderr
    assert "Traceback" not in res.output


def test_x500_reader_uses_data_timestamps_and_notes_corruption():
    data = _flight(X500)
    # the header's start time is 0 here; time zero is the first sample, the flight ~95 s
    assert 0.0 <= data.t_s[0] < 0.1 and 94 < data.t_s[-1] < 96
    assert 85 < data.airborne.sum() / data.rate_hz < 92
    assert any("corrupt" in n for n in data.notes)
    # v_xy_valid drops for about a second mid-flight
    gap = ~data.velocity_ok & data.airborne
    assert 0.5 < gap.sum() / data.rate_hz < 2.5


@pytest.mark.parametrize("axis, k_ref, t_ref", [("x", 0.94, 0.21), ("y", 1.0, 0.25)])
def test_x500_attitude_matches_reference_fit(axis, k_ref, t_ref):
    r = identify_axis(_flight(X500), axis, mass_kg=2.0, gravity_mps2=9.81)
    assert r.attitude.k_att == pytest.approx(k_ref, abs=0.05)
    assert r.attitude.t_att_s == pytest.approx(t_ref, abs=0.03)
    assert r.attitude.quality.r2 > 0.9
    # about 0.1 s of the lag is dead time at 20 Hz logging (README)
    d = r.attitude_delayed
    assert 0.03 < d.delay_s < 0.15 and d.t_att_s < r.attitude.t_att_s


def test_x500_forward_velocity_fit():
    r = identify_axis(_flight(X500), "x", mass_kg=2.0, gravity_mps2=9.81)
    v = r.velocity
    assert v is not None and v.quality.r2 > 0.9
    assert 0.1 < v.drag_per_s < 0.5  # an X500 at up to 5 m/s: rotor drag of a few tenths per second
    assert v.c_v == pytest.approx(v.drag_per_s * 2.0 / 2)


def test_quadx_attitude_works_velocity_refused():
    data = _flight(QUADX)
    assert not data.velocity_ok.any()
    for axis in ("x", "y"):
        r = identify_axis(data, axis, mass_kg=1.5, gravity_mps2=9.81)
        assert 0.7 < r.attitude.k_att < 1.2 and 0.05 < r.attitude.t_att_s < 0.4
        assert r.velocity is None
        assert "no valid horizontal velocity" in r.velocity_error and "v_xy_valid" in r.velocity_error
        assert "no usable sample in 86 s of flight" in r.velocity_error


def test_iris_sitl_warns_about_weak_excitation():
    r = identify_axis(_flight(IRIS), "y", mass_kg=1.5, gravity_mps2=9.81)
    assert any("barely excited" in w for w in r.warnings)
    assert 0.7 < r.attitude.k_att < 1.3


def test_bench_log_has_no_flight():
    with pytest.raises(LogError, match="no flight in this log"):
        read_flight(ulog_path(BENCH))


def test_cli_x500_writes_gains_plot_and_json(tmp_path, ident_app):
    log = ulog_path(X500)
    out, fig = tmp_path / "x500.toml", tmp_path / "x500.png"
    res = CliRunner().invoke(
        ident_app, ["identify", str(log), "--gains", str(GAINS), "--mass", "2.0", "--out", str(out), "--plot", str(fig)]
    )
    assert res.exit_code == 0, res.output
    assert "K_att" in res.stderr and "corrupt" in res.stderr and res.stdout == ""  # the table is for a human: stderr
    g = load_gains(out)
    assert g.model.mass_kg == 2.0 and 0.9 < g.model.k_att < 1.05 and 0.19 < g.model.t_att_s < 0.28
    assert g.name == "x500" and X500 in g.description
    assert fig.stat().st_size > 20_000
    res = CliRunner().invoke(ident_app, ["identify", str(log), "--gains", str(GAINS), "--axis", "y", "--json", "--from", "20", "--to", "70"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["axes"][0]["axis"] == "y" and doc["model"]["k_att"] > 0.8
    assert all(20 <= w[0] and w[1] <= 70 for w in doc["axes"][0]["attitude"]["windows_s"])


def test_cli_quadx_refuses_velocity_but_attitude_only_works(tmp_path, ident_app):
    log = ulog_path(QUADX)
    out = tmp_path / "q.toml"
    res = CliRunner().invoke(ident_app, ["identify", str(log), "--gains", str(GAINS), "--out", str(out)])
    assert res.exit_code == 2 and not out.exists()
    assert "K_att" in res.stderr  # the attitude fit is still shown
    assert "no valid horizontal velocity while airborne" in res.stderr and "v_xy_valid" in res.stderr
    assert "Traceback" not in res.output
    res = CliRunner().invoke(ident_app, ["identify", str(log), "--gains", str(GAINS), "--out", str(out), "--attitude-only"])
    assert res.exit_code == 0, res.output
    assert load_gains(out).model.t_d_s == load_gains(GAINS).model.t_d_s


def _ulog_without_attitude(tmp_path: Path) -> Path:
    import contextlib
    import io

    from pyulog import ULog

    with contextlib.redirect_stdout(io.StringIO()):
        u = ULog(str(ulog_path(X500)), ["vehicle_status", "actuator_armed", "vehicle_land_detected"])
    path = tmp_path / "no_attitude.ulg"
    u.write_ulog(str(path))
    return path


@pytest.mark.parametrize(
    "make, needle",
    [
        (lambda p: (p / "notes.ulg").write_text("not a log\n") and p / "notes.ulg", "not a PX4 ULog file"),
        (lambda p: p / "missing.ulg", "no such file"),
        (_ulog_without_attitude, "missing topic vehicle_attitude"),
        (lambda p: ulog_path(BENCH), "no flight in this log"),
        (lambda p: (p / "t.ulg").write_bytes(ulog_path(X500).read_bytes()[:3000]) and p / "t.ulg", "missing topic vehicle_attitude"),
    ],
    ids=["text-file", "missing-file", "no-attitude-topics", "bench-never-armed", "truncated"],
)
def test_cli_bad_logs_one_line_error(tmp_path, ident_app, make, needle):
    path = make(tmp_path)
    res = CliRunner().invoke(ident_app, ["identify", str(path), "--gains", str(GAINS)])
    _one_line_error(res, needle)


def test_cli_bad_options(tmp_path, ident_app):
    log = str(ulog_path(X500))
    _one_line_error(CliRunner().invoke(ident_app, ["identify", log, "--axis", "w"]), "--axis must be x, y, both or z")
    # the vertical axis reads the ULog's climb rate and collective; a position-hold mission hardly moves them
    _one_line_error(CliRunner().invoke(ident_app, ["identify", log, "--axis", "z"]), "explains too little of the climb rate")
    _one_line_error(CliRunner().invoke(ident_app, ["identify", log, "--from", "50", "--to", "10"]), "must be after --from")
    _one_line_error(CliRunner().invoke(ident_app, ["identify", log, "--from", "500"]), "no data between --from and --to")
    _one_line_error(CliRunner().invoke(ident_app, ["identify", log, "--gains", str(tmp_path / "nope.toml")]), "no such file")


def test_cli_gps_velocity_too_sparse_is_named(ident_app):
    # the X500 logged sensor_gps / vehicle_gps_position at 1 Hz only
    res = CliRunner().invoke(ident_app, ["identify", str(ulog_path(X500)), "--gains", str(GAINS), "--velocity-source", "gps"])
    _one_line_error(res, "logged only every 1.0 s")


def test_iris_gps_velocity_is_read():
    data = read_flight(ulog_path(IRIS), velocity="gps")
    assert data.velocity_source.startswith("vehicle_gps_position")  # the denser of the two GPS topics
    assert data.velocity_ok.sum() / data.rate_hz > 15


def test_registered_in_flightctl_cli():
    from flightctl.cli import app

    res = CliRunner().invoke(app, ["identify", "--help"])
    assert res.exit_code == 0 and "--attitude-only" in res.output
