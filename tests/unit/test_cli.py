"""The design, sim and reproduce commands as a user runs them (real subprocesses)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
GAINS = REPO / "gains" / "hexa960.toml"


def flightctl(*args, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "flightctl", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_design_json_matches_the_paper():
    r = flightctl("design", GAINS, "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["K1"] == pytest.approx(0.0814, rel=0.01)
    assert s["K2"] == pytest.approx([-0.1424, -0.0880, -0.0586], rel=0.02)
    assert s["G"] == pytest.approx([0.003, 0.0293, 0.0], abs=5e-5)
    assert len(s["ismc"]["sliding_poles"]) == 3
    assert s["reference_model"]["eq12_residual"] > 0
    assert s["authority_check"]["ok"] is True


def test_design_table_prints():
    r = flightctl("design", GAINS)
    assert r.returncode == 0 and "K1" in r.stdout and "switching authority" in r.stdout


def test_bad_gains_file_gives_one_line_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(GAINS.read_text().replace("t_att_s = 0.27", "t_att_s = -0.27"))
    for cmd in (("design", bad), ("sim", bad), ("reproduce", "--gains", bad)):
        r = flightctl(*cmd)
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "[model] t_att_s must be > 0" in lines[0], r.stderr


def test_sim_json_series_and_mass_option(tmp_path):
    png = tmp_path / "step.png"
    r = flightctl("sim", GAINS, "--controller", "rmismc", "--target", "step:5", "--mass", "7.96",
                  "--duration", "8", "--json", "--plot", png)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"linear", "quadratic"}
    lin = out["linear"]
    assert set(lin["series"]) == {"t_s", "target_mps", "v_ref_mps", "v_mps", "u_rad"}
    assert len(lin["series"]["t_s"]) == 401
    assert lin["meta"]["mass_kg"] == 7.96 and lin["meta"]["design_model"] == "hexa960"
    assert lin["metrics"]["settle_2pct_s"] < 6.0
    assert png.stat().st_size > 10_000


def test_sim_design_from_another_file(tmp_path):
    other = tmp_path / "s2.toml"
    other.write_text(GAINS.read_text().replace('name = "hexa960"', 'name = "s2"').replace("k_att = 0.93", "k_att = 1.0"))
    r = flightctl("sim", GAINS, "--design-from", other, "--plant", "linear", "--json", "--duration", "3")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["linear"]["meta"]["design_model"] == "s2"


@pytest.mark.parametrize("args,message", [
    (("--controller", "mpc"), "unknown controller"),
    (("--target", "ramp:3"), "bad target"),
    (("--mass", "-1"), "--mass must be"),
    (("--plant", "rigid"), "unknown plant"),
    (("--noise", "1"), "bad --noise"),
])
def test_sim_bad_options(args, message):
    r = flightctl("sim", GAINS, *args)
    assert r.returncode == 2 and message in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_reproduce_writes_everything(tmp_path):
    r = flightctl("reproduce", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "reproduce.json").read_text())
    assert res["table3_mass_sensitivity_ratio_A_over_C"] >= 10
    md = (tmp_path / "reproduce.md").read_text()
    assert "| K1 | 0.0814 | 0.0813 |" in md and "Table 3" in md
    for fig in ("fig6_reference_model", "fig7_rmismc_step", "fig8_lqr_ismc_step", "fig9_pid_step",
                "fig10_12_mass_cases", "fig13_model_robustness"):
        assert (tmp_path / f"{fig}.png").stat().st_size > 10_000
