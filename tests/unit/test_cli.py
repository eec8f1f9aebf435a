"""The design, sim and reproduce commands as a user runs them (real subprocesses)."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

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
    assert r.returncode == 0 and "K1" in r.stderr and "switching authority" in r.stderr and r.stdout == ""


def test_design_table_reports_the_options_beyond_the_paper():
    r = flightctl("design", "px4_sih_hex")
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stderr.split())
    assert "reference tuned (tune)" in text and "k_m x 5.6" in text
    assert "feed-forward, hedged at the limit" in text and "attitude dead time" in text
    paper = " ".join(flightctl("design", GAINS).stderr.split())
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
    assert r.stdout == "" and "Table 3" in r.stderr  # the tables on stderr (--json: the next test)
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
    """Two runs without --out get two folders; --out naming a folder with files is refused (every
    command makes its run folder the same way, commands/common.py's new_run_dir: `fly` at a port
    nobody speaks on is the quickest to leave one, a record of no flight and its run.json)."""
    nobody = ("fly", "--connect", f"udpin://127.0.0.1:{_free_udp_port()}", "--connect-timeout", "0.5", "--no-live")
    for _ in range(2):
        r = flightctl(*nobody, cwd=tmp_path)
        assert r.returncode == 4, r.stderr
    folders = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(folders) == 2 and all(f.endswith("fly") or f.endswith("fly-2") for f in folders), folders
    earlier = tmp_path / "runs" / folders[0]
    before = {p.name: p.stat().st_mtime_ns for p in earlier.iterdir()}
    assert before  # the earlier run left files
    r = flightctl(*nobody, "--out", earlier)
    assert r.returncode == 2 and "already holds an earlier run" in r.stderr
    assert {p.name: p.stat().st_mtime_ns for p in earlier.iterdir()} == before


# --- one CLI: the same names and defaults in every command -----------------------------------

SITL_GAINS = REPO / "gains" / "sitl_hexa960.toml"


def _free_udp_port() -> int:
    from sitl.runner import free_udp_ports

    return free_udp_ports(1)[0]


def _no_vehicle(*args, out: Path):
    """``fly`` at a port nobody speaks on: everything up to the connection, then exit 4 at once."""
    return flightctl("fly", "--connect", f"udpin://127.0.0.1:{_free_udp_port()}", "--connect-timeout", "0.5",
                     "--no-live", "--out", out, "--json", *args)


def _one_line(r, needle: str, code: int = 2) -> None:
    assert r.returncode == code and needle in r.stderr, (r.returncode, r.stderr)
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.fixture
def leash_at_the_tilt_limit(tmp_path):
    """sitl_hexa960 with u_max_rad 0.3 and a leash the tracking mission fits at 0.5 rad (Limits'
    default; reach 66.1 m) but not at 0.3 (68.9 m: a smaller tilt stops later): which tilt limit
    a command checks is visible without flying."""
    text = SITL_GAINS.read_text()
    text = re.sub(r"(?m)^u_max_rad = 0\.5", "u_max_rad = 0.3", text)
    text = re.sub(r"(?m)^max_distance_m = [0-9.]+", "max_distance_m = 67.5", text)
    path = tmp_path / "tight.toml"
    path.write_text(text)
    return path


def test_shipped_mission_names_in_fly_and_mission_run(tmp_path, leash_at_the_tilt_limit):
    """`fly --mission tracking` resolves the shipped mission as `mission run tracking` does (here
    both reach the leash check with the mission loaded, and stop there: nothing flies)."""
    g = leash_at_the_tilt_limit
    for name in ("tracking", "tracking.toml"):
        _one_line(flightctl("fly", "--gains", g, "--mission", name, cwd=tmp_path), "mission 'tracking' would take")
    _one_line(flightctl("mission", "run", "tracking", "--sitl", "--gains", g, cwd=tmp_path),
              "mission 'tracking' would take")
    from flightctl.builtin_missions import NAMES

    r = flightctl("fly", "--mission", "nowhere", cwd=tmp_path)
    _one_line(r, "no mission 'nowhere'")
    assert all(n in r.stderr for n in NAMES)
    r = flightctl("mission", "run", "nowhere", "--sitl", cwd=tmp_path)
    _one_line(r, "no mission 'nowhere'")
    assert all(n in r.stderr for n in (*NAMES, "payload"))


def test_resolve_mission_a_file_wins_over_a_name(tmp_path, monkeypatch):
    from flightctl.builtin_missions import builtin_path
    from flightctl.mission import MissionError, resolve_mission

    assert resolve_mission("hover") == builtin_path("hover") == resolve_mission("hover.toml")
    own = tmp_path / "hover"
    own.write_text('[[segment]]\nkind = "hold"\nduration_s = 1\n')
    monkeypatch.chdir(tmp_path)
    assert resolve_mission("hover") == Path("hover")  # a file in the working directory, read as given
    with pytest.raises(MissionError, match="no mission 'missions/hover.toml'"):
        resolve_mission("missions/hover.toml")  # a path form is never a shipped name


def test_the_tilt_limit_is_the_gains_files_unless_overridden(tmp_path, leash_at_the_tilt_limit):
    """px4_sih_hex says u_max_rad 0.6: fly flies at 0.6 without --max-tilt (it flew at 0.5); the leash
    check of fly and mission run uses the same limit; --max-tilt overrides it."""
    r = _no_vehicle("--gains", "px4_sih_hex", "--velocity", "1,0", "--duration", "1", out=tmp_path / "a")
    assert r.returncode == 4, r.stderr
    assert json.loads(r.stdout)["max_tilt_rad"] == 0.6
    assert json.loads((tmp_path / "a" / "run.json").read_text())["max_tilt_rad"] == 0.6
    g = leash_at_the_tilt_limit
    _one_line(flightctl("fly", "--gains", g, "--mission", "tracking"), "beyond the envelope's max_distance_m 67.5")
    _one_line(flightctl("mission", "run", "tracking", "--sitl", "--gains", g), "beyond the envelope's max_distance_m 67.5")
    _one_line(flightctl("mission", "run", "tracking", "--sitl", "--gains", SITL_GAINS, "--max-tilt", "2"),
              "--max-tilt must be in [0.05, 1.0] rad")
    r = _no_vehicle("--gains", g, "--mission", "tracking", "--max-tilt", "0.5", out=tmp_path / "b")
    assert r.returncode == 4 and json.loads(r.stdout)["max_tilt_rad"] == 0.5, r.stderr


def test_runspec_tilt_limit_defaults_to_the_gains_file(monkeypatch, tmp_path):
    """mission run, sweeps, campaigns: RunSpec.max_tilt_rad None is the gains file's u_max_rad."""
    from flightctl import runs
    from flightctl.gains import load_gains, resolve_gains
    from flightctl.mission import constant_velocity

    seen = []
    monkeypatch.setattr(runs, "fly", lambda opts, gains, targets, console=None: seen.append(opts.limits) or {
        "exit_code": 0, "exit_status": "OK", "exit_reason": "done", "ticks": 0, "link": {}})
    monkeypatch.setattr(runs, "flight_metrics", lambda path: {})
    m = constant_velocity(1.0, 0.0, 1.0)
    for gains, tilt, expected in (("px4_sih_hex", None, 0.6), ("sitl_hexa960", None, 0.5), ("px4_sih_hex", 0.3, 0.3)):
        path = resolve_gains(gains)
        spec = runs.RunSpec(m, path, tmp_path, max_tilt_rad=tilt)
        summary = runs._fly(spec, load_gains(path), "udpin://127.0.0.1:1", "wall", None)
        assert seen[-1].max_tilt_rad == expected and summary["max_tilt_rad"] == expected, gains


def _all_commands():
    """(command path, click command) of every command of the CLI."""
    from flightctl.cli import app

    def walk(cmd, path):
        if hasattr(cmd, "commands"):  # a group (typer's own click classes: no isinstance on click's)
            for name, sub in cmd.commands.items():
                yield from walk(sub, (*path, name))
        else:
            yield path, cmd

    return list(walk(typer.main.get_command(app), ()))


def test_controller_is_one_and_controllers_a_comma_list_everywhere():
    """One option name per meaning: --controller takes one law, --controllers a comma list."""
    seen = set()
    for path, cmd in _all_commands():
        for p in cmd.params:
            if getattr(p, "hidden", False):
                continue
            if "--controllers" in p.opts:
                assert "comma list" in (p.help or ""), (path, p.help)
                seen.add("list")
            if "--controller" in p.opts:
                assert "comma" not in (p.help or ""), (path, p.help)
                seen.add("one")
    assert seen == {"list", "one"}


def test_faults_run_controllers_and_its_old_spelling(tmp_path):
    _one_line(flightctl("faults", "run", "link-cut-3s", "--controllers", "rmismc,mpc", cwd=tmp_path),
              "--controllers: unknown mpc")
    # the old spelling still parses (a hidden alias), to the same check
    _one_line(flightctl("faults", "run", "link-cut-3s", "--controller", "mpc", cwd=tmp_path), "--controllers: unknown mpc")
    _one_line(flightctl("faults", "run", "link-cut-3s", "--controller", "pid", "--controllers", "pid", cwd=tmp_path),
              "give --controllers once")
    r = flightctl("faults", "run", "--help")
    assert "--controllers" in r.stdout and not re.search(r"--controller\b(?!s)", r.stdout), r.stdout
    assert not (tmp_path / "runs").exists()


def test_identify_velocity_source_is_the_name_fly_uses(tmp_path):
    """`--velocity` is a target in fly: identify's velocity source is --velocity-source, as in fly."""
    log = tmp_path / "any.ulg"
    _one_line(flightctl("identify", log, "--velocity-source", "rtk"), "--velocity-source must be local or gps")
    _one_line(flightctl("identify", log, "--velocity", "rtk"), "--velocity-source must be local or gps")  # old spelling
    _one_line(flightctl("identify", log, "--velocity", "gps", "--velocity-source", "gps"), "give --velocity-source once")
    help_text = flightctl("identify", "--help").stdout
    assert "--velocity-source" in help_text and not re.search(r"--velocity\b(?!-)", help_text), help_text
    fly_help = flightctl("fly", "--help").stdout
    assert "--velocity-source" in fly_help


def _helps(*cmds: tuple[str, ...]) -> dict[tuple[str, ...], str]:
    """Each command's help (the processes side by side), whitespace and click's wrapping at hyphens undone."""
    procs = {cmd: subprocess.Popen([sys.executable, "-m", "flightctl", *cmd, "--help"], cwd=REPO, text=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE) for cmd in cmds}
    texts = {}
    for cmd, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, (cmd, err)
        texts[cmd] = re.sub(r"-\s+", "-", " ".join(out.split()))
    return texts


def test_help_lists_every_shipped_file():
    """Generated from the package: every gains file, mission and fault scenario that ships."""
    from flightctl.builtin_missions import NAMES
    from flightctl.gains import builtin_gains_names

    helps = _helps(("fly",), ("design",), ("sim",), ("reproduce",), ("mission", "run"), ("mission", "sweep"),
                   ("faults", "run"), ("compare",), ("px4-identify",), ("identify",))
    gains = builtin_gains_names()
    assert len(gains) >= 4
    for cmd, text in helps.items():
        assert all(g in text for g in gains), (cmd, [g for g in gains if g not in text])
    for cmd in (("fly",), ("mission", "run"), ("compare",)):
        text = helps[cmd]
        assert all(n in text for n in NAMES), (cmd, [n for n in NAMES if n not in text])
    faults = sorted(p.stem for p in (REPO / "faults").glob("*.toml"))
    for cmd in (("faults", "run"), ("mission", "run")):
        text = helps[cmd]
        assert all(f in text for f in faults), (cmd, [f for f in faults if f not in text])


def _both_ways(run) -> None:
    """stdout is empty without --json (the table went to stderr) and one JSON document with it."""
    plain, as_json = run(False), run(True)
    assert plain[0] == 0 and as_json[0] == 0, (plain, as_json)
    assert plain[1] == "" and plain[2].strip(), plain
    json.loads(as_json[1])


def test_tables_go_to_stderr_design_sim(tmp_path):
    """(reproduce's: test_reproduce_writes_everything and test_json_is_one_document_on_stdout_whatever_the_width)"""
    def sub(*args):
        def run(as_json):
            r = flightctl(*args, *(("--json",) if as_json else ()))
            return r.returncode, r.stdout, r.stderr
        return run

    _both_ways(sub("design", GAINS))
    _both_ways(sub("sim", GAINS, "--duration", "2", "--plant", "linear"))


def test_tables_go_to_stderr_identify(tmp_path):
    from tests.ident.test_record import synthetic_record

    rec = synthetic_record(tmp_path / "rec.csv")

    def run(as_json):
        out = tmp_path / f"g{int(as_json)}.toml"
        r = flightctl("identify", rec, "--gains", GAINS, "--axis", "x", "--out", out, *(("--json",) if as_json else ()))
        return r.returncode, r.stdout, r.stderr

    _both_ways(run)


def test_tables_go_to_stderr_compare(monkeypatch, tmp_path):
    """compare without a PX4: the flights stubbed, the command's own output routed as for real."""
    from rich.table import Table

    from flightctl.cli import app
    from flightctl.px4 import compare, sitl

    table = Table(title="PX4 SIH")
    table.add_column("controller")
    table.add_row("RM-ISMC")
    monkeypatch.setattr(sitl, "locate", lambda: (tmp_path, ""))
    monkeypatch.setattr(compare, "run_comparison", lambda spec, progress: {
        "mission": "m", "runs": {"m1kg": {"rmismc": {"exit_code": 0}}}, "verdict": ["RM-ISMC tracks"]})
    monkeypatch.setattr(compare, "rich_tables", lambda results, spec: [table])
    runs = iter((tmp_path / "a", tmp_path / "b"))

    def run(as_json):
        r = CliRunner().invoke(app, ["compare", "--px4", "--mass", "0", "--controllers", "rmismc", "--out",
                                     str(next(runs)), *(["--json"] if as_json else [])])
        assert "RM-ISMC" in r.stderr, r.stderr
        return r.exit_code, r.stdout, r.stderr

    _both_ways(run)


def test_compare_px4_params_reach_every_flight_and_bad_ones_fail_in_one_line(monkeypatch, tmp_path):
    """--px4-param NAME=VALUE (repeatable) is a boot parameter of every PX4 the comparison starts;
    a malformed one, or SIH_MASS (that is --mass), fails before any PX4 starts."""
    from flightctl.cli import app
    from flightctl.px4 import compare, sitl

    seen = []
    monkeypatch.setattr(sitl, "locate", lambda: (tmp_path, ""))
    monkeypatch.setattr(compare, "run_comparison", lambda spec, progress: seen.append(spec) or {
        "mission": "m", "runs": {"m1kg": {"rmismc": {"exit_code": 0}}}, "verdict": []})
    monkeypatch.setattr(compare, "rich_tables", lambda results, spec: [])
    base = ["compare", "--px4", "--mass", "0", "--controllers", "rmismc"]
    r = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "ok"), "--px4-param", "EKF2_GYR_NOISE=0.1",
                                 "--px4-param", "COM_OF_LOSS_T=2"])
    assert r.exit_code == 0, r.output
    assert seen[0].px4_params == {"EKF2_GYR_NOISE": 0.1, "COM_OF_LOSS_T": 2}
    assert isinstance(seen[0].px4_params["COM_OF_LOSS_T"], int)
    for bad, says in (("EKF2_GYR_NOISE", "expected NAME=VALUE"), ("ekf2_gyr_noise=0.1", "expected NAME=VALUE"),
                      ("EKF2_GYR_NOISE=fast", "must be a number"), ("EKF2_GYR_NOISE=nan", "must be finite"),
                      ("SIH_MASS=1.5", "SIH_MASS is --mass")):
        r = CliRunner().invoke(app, [*base, "--out", str(tmp_path / "bad"), "--px4-param", bad])
        assert r.exit_code == 2 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1, (bad, r.stderr)
    assert len(seen) == 1 and not (tmp_path / "bad").exists()


def test_a_comparison_s_px4_params_boot_every_px4_beside_the_payload_mass(monkeypatch, tmp_path):
    """CompareSpec.px4_params go into each Px4Sitl's parameters, SIH_MASS only on the payload flight."""
    from flightctl.px4 import compare

    booted = []

    class FakePx4:  # records what PX4 would boot with; the flight itself is stubbed below
        def __init__(self, **kw):
            booted.append(kw["params"])

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        offboard_url = "udpin:0.0.0.0:1"

        def ulogs(self):
            return []

    monkeypatch.setattr(compare, "Px4Sitl", FakePx4)
    monkeypatch.setattr("flightctl.runs.fly_run", lambda run, console=None: {"exit_code": 0})
    spec = compare.CompareSpec(out_dir=tmp_path, gains=Path("px4_sih_hex"), mission=compare.missions.COMPARE,
                               px4_params={"EKF2_GYR_NOISE": 0.1})
    for mass in (compare.NOMINAL_MASS_KG, compare.PAYLOAD_MASS_KG):
        summary = compare._fly_on_fresh_px4(spec, "rmismc", mass, tmp_path / f"{mass:g}")
        assert summary["px4_params"] == booted[-1]
    assert booted == [{"EKF2_GYR_NOISE": 0.1}, {"EKF2_GYR_NOISE": 0.1, "SIH_MASS": 1.815}]


@pytest.mark.sitl
def test_report_reads_a_fly_run(tmp_path, sitl_factory, fly):
    """fly leaves run.json (its --json summary) in its run folder, so `report` takes a fly run."""
    sitl = sitl_factory()
    record = tmp_path / "run"
    f = fly(sitl, record, "--takeoff", "3", "--velocity", "2,0", "--duration", "3", "--no-land")
    assert f.wait() == 0, f.stderr[-3000:]
    run_json = json.loads((record / "run.json").read_text())
    assert run_json == f.summary and run_json["mission"] == "velocity" and run_json["controller"] == "rmismc"
    assert run_json["metrics"]["ticks"] > 100 and math.isfinite(run_json["metrics"]["abs_error_mean_mps"])
    r = flightctl("report", record, "--out", tmp_path / "rep", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert [x["label"] for x in doc["runs"]] == ["rmismc velocity"] and doc["runs"][0]["exit_code"] == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| rmismc velocity | rmismc |" in md and (tmp_path / "rep" / "tracks.png").stat().st_size > 5_000
