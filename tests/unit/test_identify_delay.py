"""`flightctl identify` carries the attitude loop's dead time into the gains file (t_delay_s).

A synthetic flight record of eq. (5) with a 0.1 s dead time on the attitude target: with
``--delay`` (or a base file that models a dead time) the written file has the dead-time fit's
K_att, T_att and t_delay_s; by default on the paper's base file the first-order fit and
t_delay_s = 0, as before.
"""

from __future__ import annotations

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from flightctl.gains import dump_gains, load_gains
from flightctl.ident.fit import delay_signal, simulate_eq5
from flightctl.ident.record import write_record_csv

from tests.conftest import PAPER_GAINS

DT = 0.02
K, T, TAU, DRAG, T_D = 0.97, 0.15, 0.10, 0.8, 0.05


@pytest.fixture
def ident_app() -> typer.Typer:
    from flightctl.ident.command import register

    app = typer.Typer(pretty_exceptions_enable=False)

    @app.callback()
    def _main() -> None:
        pass

    register(app)
    return app


def _record(path, n=6000, seed=3):
    rng = np.random.default_rng(seed)
    u = np.zeros(n)
    i = 0
    while i < n:  # doublets of random width and sign
        w = int(rng.integers(20, 100))
        a = rng.choice([-1.0, 1.0]) * 0.08 * rng.uniform(0.5, 1.0)
        u[i:i + w], u[i + w:i + 2 * w] = a, -a
        i += 2 * w + int(rng.integers(0, 60))
    u = u[:n]
    x = simulate_eq5(delay_signal(u, TAU, DT), DT, K, T, DRAG, T_D, 9.81)
    th, vd = x[:, 0] + rng.normal(0, 0.001, n), x[:, 3] + rng.normal(0, 0.01, n)
    cols = {"t_s": np.arange(n) * DT, "pitch_rad": -th, "roll_rad": np.zeros(n), "yaw_rad": np.zeros(n),
            "pitch_sp_rad": -u, "roll_sp_rad": np.zeros(n), "vn_mps": vd, "ve_mps": np.zeros(n), "vd_mps": np.zeros(n)}
    airborne = np.ones(n, dtype=bool)
    airborne[:50] = airborne[-50:] = False
    cols["airborne"] = airborne
    write_record_csv(path, cols)
    return path


def test_delay_fit_is_written_when_asked(tmp_path, ident_app):
    rec = _record(tmp_path / "rec.csv")
    runner = CliRunner()
    plain, delayed = tmp_path / "plain.toml", tmp_path / "delayed.toml"
    args = ["identify", str(rec), "--gains", str(PAPER_GAINS), "--axis", "x", "--mass", "1.0"]
    assert runner.invoke(ident_app, args + ["--out", str(plain)]).exit_code == 0
    res = runner.invoke(ident_app, args + ["--out", str(delayed), "--delay"])
    assert res.exit_code == 0, res.output
    p, d = load_gains(plain).model, load_gains(delayed).model
    assert p.t_delay_s == 0.0 and p.t_att_s > T + 0.5 * TAU  # the first-order fit lumps the dead time into T
    assert d.t_delay_s == pytest.approx(TAU, abs=0.01)
    assert d.k_att == pytest.approx(K, rel=0.03) and d.t_att_s == pytest.approx(T, rel=0.08)
    assert "dead-time fit" in delayed.read_text().split("[meta]")[0]


def test_base_file_with_a_dead_time_gets_the_delay_fit(tmp_path, ident_app):
    base = tmp_path / "base.toml"
    dump_gains(load_gains(PAPER_GAINS).with_model(t_delay_s=0.05), base)
    rec = _record(tmp_path / "rec.csv")
    out = tmp_path / "new.toml"
    res = CliRunner().invoke(ident_app, ["identify", str(rec), "--gains", str(base), "--axis", "x", "--mass", "1.0",
                                         "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert load_gains(out).model.t_delay_s == pytest.approx(TAU, abs=0.01)
    res = CliRunner().invoke(ident_app, ["identify", str(rec), "--gains", str(base), "--axis", "x", "--mass", "1.0",
                                         "--out", str(tmp_path / "no.toml"), "--no-delay"])
    assert res.exit_code == 0 and load_gains(tmp_path / "no.toml").model.t_delay_s == 0.0
