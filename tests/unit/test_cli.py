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


def test_design_table_reports_the_options_beyond_the_paper():
    r = flightctl("design", "px4_sih_hex")
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert "reference tuned (tune)" in text and "k_m x 5.6" in text
    assert "feed-forward, hedged at the limit" in text and "attitude dead time" in text
    paper = " ".join(flightctl("design", GAINS).stdout.split())
    assert "the paper's (eq. 20)" in paper and "reference tuned" not in paper and "dead time" not in paper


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


def test_help_shows_gains_sections_verbatim():
    """Help texts are plain text: "[pid]" names a gains-file section, it is not rich markup."""
    r = subprocess.run([sys.executable, "-m", "flightctl", "compare", "--help"], cwd=REPO, capture_output=True,
                       text=True, timeout=60, env={**__import__("os").environ, "COLUMNS": "200"})
    assert r.returncode == 0 and "the PID ([pid])" in " ".join(r.stdout.split()), r.stdout


def test_design_by_shipped_name_from_any_directory(tmp_path):
    for name in ("hexa960", "hexa960.toml", "gains/hexa960.toml"):
        r = flightctl("design", name, "--json", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["gains"] == "hexa960"
    r = flightctl("design", "gains/nonesuch.toml", cwd=tmp_path)
    assert r.returncode == 2 and "give a path, or one of hexa960, px4_sih_hex, sitl_hexa960" in r.stderr


def test_json_is_one_document_on_stdout_whatever_the_width(tmp_path):
    """rich wraps at 80 columns when stdout is not a terminal: --json must not go through it."""
    r = subprocess.run([sys.executable, "-m", "flightctl", "reproduce", "--out", tmp_path / "rep", "--json"], cwd=REPO,
                       capture_output=True, text=True, timeout=120, env={**__import__("os").environ, "COLUMNS": "40"})
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["out"] == str(tmp_path / "rep") and "table3_mass_sensitivity_ratio_A_over_C" in doc
    assert "wrote" in r.stderr


def test_runs_never_overwrite_an_earlier_run(tmp_path):
    """Two runs without --out get two folders; --out naming a folder with files is refused."""
    for _ in range(2):
        r = flightctl("reproduce", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(folders) == 2 and all(f.endswith("reproduce") or f.endswith("reproduce-2") for f in folders), folders
    earlier = tmp_path / "runs" / folders[0]
    before = {p.name: p.stat().st_mtime_ns for p in earlier.iterdir()}
    r = flightctl("reproduce", "--out", earlier)
    assert r.returncode == 2 and "already holds an earlier run" in r.stderr
    assert {p.name: p.stat().st_mtime_ns for p in earlier.iterdir()} == before
