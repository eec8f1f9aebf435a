"""The flight-record CSV path, on a synthetic record of the eq. (5) model with known parameters."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from flightctl.gains import load_gains
from flightctl.ident.identify import identify_axis
from flightctl.ident.logs import LogError, read_flight
from flightctl.ident.record import RECORD_COLUMNS, RECORD_HEADER, format_record_row, write_record_csv

from .conftest import GAINS, excitation_rad, simulate_axis

DT = 0.02
TRUE = {"x": (0.93, 0.27, 0.5, 0.2), "y": (1.05, 0.22, 0.7, 0.15)}  # K, T, 2Cv/m, t_d per axis
YAW_RAD = 0.7  # constant heading, not north: the reader must rotate NED into the heading frame


def synthetic_record(path: Path, seed: int = 7, n: int = 7500, noise: bool = True) -> Path:
    """150 s at 50 Hz: 2 s on the ground at each end, 1 s of invalid velocity mid-flight."""
    rng = np.random.default_rng(seed)
    cols = {}
    u_x, u_y = excitation_rad(n, DT, rng), excitation_rad(n, DT, rng)
    th_x, vd_x = simulate_axis(u_x, DT, *TRUE["x"])
    th_y, vd_y = simulate_axis(u_y, DT, *TRUE["y"])
    att_noise = (lambda: rng.normal(0, 0.002, n)) if noise else (lambda: 0.0)
    vel_noise = (lambda: rng.normal(0, 0.03, n)) if noise else (lambda: 0.0)
    v_fwd, v_right = vd_x + vel_noise(), vd_y + vel_noise()
    c, s = np.cos(YAW_RAD), np.sin(YAW_RAD)
    cols["t_s"] = 1234.5 + np.arange(n) * DT  # any origin
    cols["pitch_rad"] = -(th_x + att_noise())  # the x axis uses theta = -pitch
    cols["roll_rad"] = th_y + att_noise()
    cols["yaw_rad"] = np.full(n, YAW_RAD)
    cols["pitch_sp_rad"] = -u_x
    cols["roll_sp_rad"] = u_y
    cols["vn_mps"] = v_fwd * c - v_right * s
    cols["ve_mps"] = v_fwd * s + v_right * c
    cols["vd_mps"] = np.zeros(n)
    cols["vn_mps"][4000:4050] = np.nan  # invalid for 1 s
    cols["ve_mps"][4000:4050] = np.nan
    airborne = np.ones(n, dtype=bool)
    airborne[:100] = airborne[-100:] = False
    cols["airborne"] = airborne
    write_record_csv(path, cols)
    return path


def test_header_and_row_contract():
    assert RECORD_HEADER.split(",")[: len(RECORD_COLUMNS)] == list(RECORD_COLUMNS)
    assert RECORD_COLUMNS == ("t_s", "roll_rad", "pitch_rad", "yaw_rad", "roll_sp_rad", "pitch_sp_rad", "vn_mps", "ve_mps")
    row = format_record_row(1.0, 0.1, -0.2, 3.0, 0.0, 0.5, float("nan"), 2.0, airborne=False)
    assert row.split(",") == ["1.0", "0.1", "-0.2", "3.0", "0.0", "0.5", "", "2.0", "", "0"]


def test_reader_grid_mask_and_validity(tmp_path):
    data = read_flight(synthetic_record(tmp_path / "rec.csv", noise=False))
    assert data.rate_hz == 50.0 and data.t_s[0] == 0.0 and data.t_s.size == 7500
    assert not data.airborne[:100].any() and data.airborne[100:-100].all()
    assert not data.velocity_ok[4000:4050].any() and data.velocity_ok[3990] and data.velocity_ok[4060]


def test_recovers_known_model_per_axis(tmp_path):
    data = read_flight(synthetic_record(tmp_path / "rec.csv"))
    for axis, (k, t, drag, t_d) in TRUE.items():
        r = identify_axis(data, axis, mass_kg=5.96, gravity_mps2=9.81)
        assert r.attitude.k_att == pytest.approx(k, rel=0.02), axis
        assert r.attitude.t_att_s == pytest.approx(t, rel=0.03), axis
        assert r.velocity is not None and r.velocity_error is None
        assert r.velocity.drag_per_s == pytest.approx(drag, rel=0.04), axis
        assert r.velocity.c_v == pytest.approx(drag * 5.96 / 2, rel=0.04), axis
        assert r.velocity.t_d_s == pytest.approx(t_d, rel=0.06), axis
        assert r.warnings == ()
        # the invalid second splits the flight: no velocity window spans it
        assert all(w.i1 <= 4000 or w.i0 >= 4050 for w in r.velocity_windows)


def test_cli_writes_gains_and_plot(tmp_path, ident_app):
    rec = synthetic_record(tmp_path / "rec.csv")
    out, fig = tmp_path / "new.toml", tmp_path / "fig.png"
    res = CliRunner().invoke(ident_app, ["identify", str(rec), "--gains", str(GAINS), "--axis", "x", "--out", str(out), "--plot", str(fig)])
    assert res.exit_code == 0, res.output
    assert "K_att" in res.stderr and "t_d" in res.stderr and res.stdout == ""  # the table is for a human: stderr
    g = load_gains(out)
    base = load_gains(GAINS)
    assert g.model.k_att == pytest.approx(0.93, rel=0.02)
    assert g.model.t_att_s == pytest.approx(0.27, rel=0.03)
    assert g.model.c_v == pytest.approx(0.5 * base.model.mass_kg / 2, rel=0.04)
    assert g.model.t_d_s == pytest.approx(0.2, rel=0.06)
    assert g.name == "new" and "rec.csv" in g.description
    assert g.ismc == base.ismc and g.kalman == base.kalman and g.envelope == base.envelope  # tunables kept
    assert fig.stat().st_size > 10_000


def test_cli_json_and_mass_option(tmp_path, ident_app):
    import json

    rec = synthetic_record(tmp_path / "rec.csv")
    res = CliRunner().invoke(ident_app, ["identify", str(rec), "--gains", str(GAINS), "--mass", "2.0", "--json", "--from", "10", "--to", "140"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [a["axis"] for a in doc["axes"]] == ["x", "y"]
    vx = doc["axes"][0]["velocity"]
    assert vx["mass_kg"] == 2.0 and vx["c_v"] == pytest.approx(vx["drag_per_s"] * 1.0)
    assert all(10 <= w[0] and w[1] <= 140 for a in doc["axes"] for w in a["attitude"]["windows_s"])


@pytest.mark.parametrize(
    "text, needle",
    [
        ("t_s,roll_rad\n0,0\n0.02,0\n", "no column pitch_rad"),
        (RECORD_HEADER + "\n", "fewer than 2 rows"),
        (RECORD_HEADER + "\n0,0,0,0,0,0,0,0,,0\n0.02,0,0,0,0,0,0,0,,0\n", "no flight in this record"),
        (RECORD_HEADER + "\n0,0,0,0,0,0,0,0,,1\n0.0,0,0,0,0,0,0,0,,1\n", "fewer than 2 rows at distinct times"),
        (RECORD_HEADER + "\n0.02,0,0,0,0,0,0,0,,1\n0.0,0,0,0,0,0,0,0,,1\n", "finite and increasing"),
        (RECORD_HEADER + "\n0,x,0,0,0,0,0,0,,1\n0.02,0,0,0,0,0,0,0,,1\n", "row 2 column roll_rad"),
    ],
)
def test_bad_records_one_line_error(tmp_path, ident_app, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(LogError, match=needle):
        read_flight(path)
    res = CliRunner().invoke(ident_app, ["identify", str(path), "--gains", str(GAINS)])
    assert res.exit_code == 2
    assert needle in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert "Traceback" not in res.output


def test_record_without_valid_velocity_refuses_velocity_fit(tmp_path, ident_app):
    rec = synthetic_record(tmp_path / "rec.csv")
    lines = rec.read_text().splitlines()
    header = lines[0].split(",")
    jn, je = header.index("vn_mps"), header.index("ve_mps")
    rows = [line.split(",") for line in lines[1:]]
    for r in rows:
        r[jn] = r[je] = ""
    rec.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    out = tmp_path / "g.toml"
    res = CliRunner().invoke(ident_app, ["identify", str(rec), "--gains", str(GAINS), "--out", str(out)])
    assert res.exit_code == 2 and not out.exists()
    assert "no valid horizontal velocity while airborne" in res.stderr
    res = CliRunner().invoke(ident_app, ["identify", str(rec), "--gains", str(GAINS), "--out", str(out), "--attitude-only"])
    assert res.exit_code == 0, res.output
    doc = tomllib.loads(out.read_text())
    base = load_gains(GAINS)
    assert doc["model"]["c_v"] == base.model.c_v and doc["model"]["t_d_s"] == base.model.t_d_s
    assert doc["model"]["k_att"] != base.model.k_att


def _turning_flight_ned(n: int, rng: np.random.Generator, drag: float, t_d: float, yaw_rate_rps: float):
    """A vehicle turning at a steady yaw rate while flying forward, integrated in NED.

    Heading-frame acceleration ``g [theta_x, theta_y]`` rotated by yaw into NED, isotropic drag,
    and the NED measurement lagged by ``t_d``; RK-free fine Euler at 1 kHz (error << noise).
    """
    from flightctl.ident.fit import simulate_attitude_rad

    k, t_att, g = 1.0, 0.2, 9.81
    u_x = 0.12 + 0.5 * excitation_rad(n, DT, rng)  # about 2.4 m/s forward plus doublets
    u_y = excitation_rad(n, DT, rng)
    th_x = simulate_attitude_rad(u_x, u_x[0] * k, DT, k, t_att)
    th_y = simulate_attitude_rad(u_y, 0.0, DT, k, t_att)
    sub = 20
    h = DT / sub
    v = np.array([g * th_x[0] / drag, 0.0])
    v_d = v.copy()
    vn, ve, yaw = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        yaw[i] = yaw_rate_rps * i * DT
        vn[i], ve[i] = v_d
        for j in range(sub):
            tt = (i + j / sub) * DT
            psi = yaw_rate_rps * tt
            # theta between samples: linear (what the FOH in the fit assumes), last sample held
            a = j / sub
            tx = th_x[i] if i + 1 == n else (1 - a) * th_x[i] + a * th_x[i + 1]
            ty = th_y[i] if i + 1 == n else (1 - a) * th_y[i] + a * th_y[i + 1]
            c, s = np.cos(psi), np.sin(psi)
            acc = g * np.array([c * tx - s * ty, s * tx + c * ty]) - drag * v
            v_d = v_d + h * (v - v_d) / t_d
            v = v + h * acc
    return u_x, u_y, th_x, th_y, yaw, vn, ve


def test_turning_flight_needs_the_rotating_frame_term(tmp_path):
    from flightctl.ident.fit import fit_velocity

    rng = np.random.default_rng(11)
    n = 4000  # 80 s, two full turns at 0.16 rad/s
    drag, t_d = 0.5, 0.1
    u_x, u_y, th_x, th_y, yaw, vn, ve = _turning_flight_ned(n, rng, drag, t_d, 0.16)
    cols = {
        "t_s": np.arange(n) * DT, "roll_rad": th_y, "pitch_rad": -th_x, "yaw_rad": np.angle(np.exp(1j * yaw)),  # wrapped, as logged
        "roll_sp_rad": u_y, "pitch_sp_rad": -u_x, "vn_mps": vn, "ve_mps": ve,
    }
    write_record_csv(tmp_path / "turn.csv", cols)
    data = read_flight(tmp_path / "turn.csv")
    for axis in ("x", "y"):
        r = identify_axis(data, axis, mass_kg=1.0, gravity_mps2=9.81)
        assert r.velocity is not None
        assert r.velocity.drag_per_s == pytest.approx(drag, rel=0.05), axis
        assert r.velocity.quality.r2 > 0.98, axis
        # the same windows without the transport term: the lateral axis is badly wrong
        naive = fit_velocity(
            [r.signals.theta_rad[w.i0 : w.i1] for w in r.velocity_windows],
            [r.signals.v_mps[w.i0 : w.i1] for w in r.velocity_windows],
            DT, 9.81, 1.0,
        )
        if axis == "y":
            # in a steady turn r v_fwd / g is nearly constant, so the per-window bias soaks up most
            # of it; what is left still shows: measured 7x the residual and a 16 % drag error
            assert naive.quality.rmse > 3 * r.velocity.quality.rmse
            assert abs(naive.drag_per_s - drag) > 3 * abs(r.velocity.drag_per_s - drag)


def test_streaming_writer_round_trip(tmp_path):
    from flightctl.ident.record import RecordWriter

    path = tmp_path / "stream.csv"
    with RecordWriter(path, flush_every=7) as rec:
        for i in range(300):
            t = i * DT
            rec.write(100.0 + t, 0.01, -0.02, 1.0, 0.0, -0.03, 0.5 if i != 150 else float("nan"), -0.25, vd_mps=0.0, airborne=10 <= i < 290)
    data = read_flight(path)
    assert data.t_s.size == 300 and np.isclose(data.t_s[-1], 299 * DT)
    assert data.airborne.sum() == 280
    assert np.isnan(data.vn_mps[150]) and np.isclose(data.vn_mps[149], 0.5)
    assert np.allclose(data.pitch_sp_rad, -0.03) and np.allclose(data.yaw_rad, 1.0)
