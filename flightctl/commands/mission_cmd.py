"""``flightctl mission run|sweep``, ``flightctl report`` and ``flightctl demo``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from flightctl.builtin_missions import NAMES as MISSION_NAMES
from flightctl.commands.common import console, fail, new_run_dir, print_json
from flightctl.jsonio import dumps
from flightctl.commands.faults_cmd import shipped_scenario_names
from flightctl.control.base import CONTROLLERS
from flightctl.gains import builtin_gains_names

# the shipped files, listed from the package: a new mission or gains file shows up in every help text
_MISSIONS = ", ".join(MISSION_NAMES)
_GAINS = ", ".join(builtin_gains_names())

mission_app = typer.Typer(help=f"Fly the shipped missions ({_MISSIONS}; payload: tracking without and with a payload) "
                          "or your own.", no_args_is_help=True, rich_markup_mode=None)


def _gains_path(path: Optional[Path], sitl: bool) -> Path:
    """The gains file (a path or a shipped name), checked; default the SITL's (with --sitl) or the paper's."""
    from flightctl.gains import GainsError, load_gains, resolve_gains

    chosen = path if path is not None else Path("sitl_hexa960" if sitl else "hexa960")
    try:
        load_gains(chosen)
        return resolve_gains(chosen)
    except GainsError as exc:
        fail(str(exc))


def _load_mission(name_or_file: str):
    from flightctl.mission import MissionError, load_mission, resolve_mission

    try:  # the resolver `fly --mission` uses too; `payload` is this command's own
        return load_mission(resolve_mission(name_or_file, also=("payload",)))
    except MissionError as exc:
        fail(str(exc))


def _check_leash(m, gains_path: Path, max_tilt_rad: float | None = None) -> None:
    """A mission that would carry the vehicle beyond the gains file's leash is refused before it flies
    (at the tilt limit the run flies: the gains file's u_max_rad unless given)."""
    from flightctl.gains import GainsError, load_gains
    from flightctl.leash import Leash, mission_problem

    try:
        gains = load_gains(gains_path)
    except GainsError as exc:
        fail(str(exc))
    problem = mission_problem(m, Leash.from_gains(gains), max_tilt_rad or gains.ismc.u_max_rad)
    if problem:
        fail(f"{problem} (gains {gains_path})")


def _sitl_spec(vehicle, payload, wind, cg_offset, seed):
    from flightctl.runs import SitlSpec

    mean = gust = 0.0
    if wind:
        try:
            parts = [float(x) for x in wind.split(",")]
            mean, gust = (parts + [0.0])[:2]
            if len(parts) > 2 or mean < 0 or gust < 0:
                raise ValueError
        except ValueError:
            fail(f"bad --wind {wind!r}: use MEAN[,GUST] in m/s")
    cg = None
    if cg_offset:
        try:
            cg = tuple(float(x) for x in cg_offset.split(","))
            if len(cg) != 3:
                raise ValueError
        except ValueError:
            fail(f"bad --cg-offset {cg_offset!r}: use X,Y,Z in m (FRD)")
    if payload is not None and not 0 <= payload <= 20:
        fail(f"--payload must be in [0, 20] kg (got {payload:g})")
    return SitlSpec(vehicle=vehicle, payload_kg=payload or 0.0, wind_mps=mean, gust_mps=gust, cg_offset_m=cg, seed=seed)


def _progress() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeElapsedColumn(), console=console, transient=False)


def run_payload_campaign(mission, gains: Path, out: Path, base, payload_kg: float, jobs: int,
                         max_tilt_rad: float | None = None) -> tuple[Path, dict, int]:
    """Fly the payload pairs; (report path, Table 4, the first non-zero flight exit code or 0).
    ``max_tilt_rad``: the runs' tilt limit (None: the gains file's u_max_rad)."""
    import dataclasses

    from flightctl.campaigns import payload_specs, run_specs
    from flightctl.report import table4, load_run, write_report

    specs = [dataclasses.replace(s, max_tilt_rad=max_tilt_rad) if max_tilt_rad is not None else s
             for s in payload_specs(mission, gains, out, base, payload_kg)]
    with _progress() as prog:
        task = prog.add_task(f"flying {mission.name} with and without +{payload_kg:g} kg", total=len(specs))
        results = run_specs(specs, jobs=jobs, on_done=lambda r: prog.advance(task))
    report = write_report([s.out_dir for s in specs], out, title=f"Payload: {mission.name}, +{payload_kg:g} kg")
    code = next((int(r["exit_code"]) for r in results if r["exit_code"]), 0)
    return report, table4([load_run(s.out_dir) for s in specs]), code


def print_table4(t4: dict) -> None:
    """Table 4 for a human (stderr)."""
    from flightctl.report import table4_markdown
    from rich.markdown import Markdown

    console.print(Markdown(table4_markdown(t4)))
    if "pid" in t4 and "rmismc" in t4:
        a, c = t4["pid"]["pct_abs_error_mean_mps"], t4["rmismc"]["pct_abs_error_mean_mps"]
        console.print(f"change in mean |r - v| with payload: PID {a:+.1f} %, RM-ISMC {c:+.1f} % "
                      f"(variance: PID {t4['pid']['pct_error_var']:+.1f} %, RM-ISMC {t4['rmismc']['pct_error_var']:+.1f} %)")


@mission_app.command("run")
def mission_run(
    mission: str = typer.Argument(..., help=f"a shipped mission ({_MISSIONS}), payload (tracking without and with "
                                  "--payload, by RM-ISMC and PID), or a mission TOML file"),
    sitl: bool = typer.Option(False, "--sitl", help="start the in-repo SITL (lockstep, fast) and fly it"),
    connect: Optional[str] = typer.Option(None, help="fly a vehicle at this URL instead (e.g. udpin:0.0.0.0:14540)"),
    vehicle: Optional[str] = typer.Option(None, help="SITL vehicle file"),
    payload: Optional[float] = typer.Option(None, help="SITL payload (kg) from the start; 'payload' mission: the added mass"),
    wind: Optional[str] = typer.Option(None, help="SITL wind MEAN[,GUST] (m/s)"),
    cg_offset: Optional[str] = typer.Option(None, help="SITL CG offset X,Y,Z (m, FRD), e.g. 0,0.04,0"),
    controller: str = typer.Option("rmismc", help=f"one of {', '.join(CONTROLLERS)}"),
    gains: Optional[Path] = typer.Option(None, help=f"gains file or shipped name ({_GAINS}; default: sitl_hexa960 with "
                                         "--sitl, else hexa960)"),
    max_tilt: Optional[float] = typer.Option(None, help="tilt limit (rad; default the gains file's [ismc] u_max_rad)"),
    out: Optional[Path] = typer.Option(None, help="run folder, new or empty (default runs/<time>-<mission>)"),
    seed: int = typer.Option(0, help="SITL seed"),
    takeoff: float = typer.Option(5.0, help="take-off altitude (m)"),
    jobs: int = typer.Option(1, help="parallel flights for the payload mission"),
    faults: Optional[str] = typer.Option(None, help="SITL: a fault scenario file or shipped name ("
                                         + ", ".join(shipped_scenario_names()) + "); the run notes when each fault "
                                         "started and ended"),
    as_json: bool = typer.Option(False, "--json", help="print the run's summary as JSON on stdout"),
) -> None:
    """Fly a mission and leave a run folder (flight record, tlog, report)."""
    from flightctl.exits import ExitCode
    from flightctl.runs import RunSpec, fly_run
    from flightctl.report import write_report

    if controller not in CONTROLLERS:
        fail(f"unknown controller {controller!r} (choose from {', '.join(CONTROLLERS)})")
    if sitl == (connect is not None):
        fail("give exactly one of --sitl or --connect URL")
    if max_tilt is not None and not 0.05 <= max_tilt <= 1.0:
        fail(f"--max-tilt must be in [0.05, 1.0] rad (got {max_tilt:g})")
    gains_path = _gains_path(gains, sitl)
    base = _sitl_spec(vehicle, None if mission == "payload" else payload, wind, cg_offset, seed)
    if faults is not None:
        import dataclasses

        from flightctl.fault_campaign import FaultScenarioError, load, scenario_paths

        if not sitl:
            fail("--faults are applied by the SITL: use --sitl")
        try:
            (fault_file,) = scenario_paths([faults], False)
            load(fault_file)
        except FaultScenarioError as exc:
            fail(str(exc))
        base = dataclasses.replace(base, faults=str(fault_file))
    if mission == "payload":
        if not sitl:
            fail("the payload mission adds mass in the SITL: use --sitl")
        m = _load_mission("tracking")
        _check_leash(m, gains_path, max_tilt)
        out = new_run_dir(out, mission)
        report, t4, code = run_payload_campaign(m, gains_path, out, base, payload or 4.86, jobs, max_tilt)
        print_table4(t4)
        console.print(f"report: {report}")
        if as_json:
            print_json({"mission": "payload", "out": str(out), "report": str(report), "exit_code": code, "table4": t4})
        raise typer.Exit(code)
    m = _load_mission(mission)
    _check_leash(m, gains_path, max_tilt)
    out = new_run_dir(out, m.name)
    spec = RunSpec(m, gains_path, out, controller=controller, connect=connect, sitl=base if sitl else None,
                   takeoff_alt_m=takeoff, label=f"{controller} {m.name}", max_tilt_rad=max_tilt)
    with _progress() as prog:
        prog.add_task(f"flying {m.name} ({m.duration_s:g} s) with {controller}", total=None)
        summary = fly_run(spec, console=None)
    report = write_report([out], out, title=f"{m.name} with {controller}")
    headline = {k: summary[k] for k in ("exit_reason", "exit_code")} | {
        k: summary["metrics"].get(k) for k in ("abs_error_mean_mps", "rms_error_mps", "error_mean_mps", "error_var",
                                               "peak_tilt_rad", "altitude_max_dev_m")}
    console.print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in headline.items()))
    console.print(f"run folder: {out}  report: {report}")
    if as_json:
        print_json(summary | {"out": str(out), "report": str(report)})
    if summary["exit_code"] != ExitCode.OK:
        raise typer.Exit(int(summary["exit_code"]))


# allowed ranges of each sweep's values (a typo must not fly a 200 kg payload)
_SWEEP_RANGES = {"payload": (0.0, 20.0), "wind": (0.0, 15.0), "cg": (-0.1, 0.1), "model": (0.5, 1.5)}


@mission_app.command("sweep")
def mission_sweep(
    kind: str = typer.Argument("payload", help="what varies: payload (kg), wind (mean, m/s), cg (lateral CG offset, "
                               "m) or model (the controller designed on k_att times this)"),
    values: Optional[str] = typer.Option(None, "--values", help="LO:HI:STEP or a comma list (default per kind)"),
    payload: Optional[str] = typer.Option(None, help="the payload sweep's values (as --values)"),
    seeds: int = typer.Option(2, help="seeds (gusts/noise) per value"),
    jobs: int = typer.Option(2, help="parallel SITL flights (local process pool)"),
    dask: Optional[str] = typer.Option(None, help="fly on a dask.distributed cluster instead, e.g. tcp://HOST:8786 "
                                       "(each worker starts its own SITLs)"),
    gains: Optional[Path] = typer.Option(None, help=f"gains file or shipped name ({_GAINS}; default sitl_hexa960)"),
    wind: Optional[str] = typer.Option("2,0.5", help="wind MEAN[,GUST] for every flight (the wind sweep varies MEAN)"),
    out: Optional[Path] = typer.Option(None, help="output folder, new or empty (default runs/<time>-sweep)"),
    short: bool = typer.Option(False, "--short", help="a short tracking mission (for quick checks)"),
    as_json: bool = typer.Option(False, "--json", help="print the sweep's summary as JSON on stdout"),
) -> None:
    """Monte Carlo: many SITL flights over a payload, wind, CG offset or model-error range and seeds."""
    from flightctl.campaigns import SWEEPS, parse_range, plot_sweep, run_specs, sweep_specs, sweep_summary

    if kind not in SWEEPS:
        fail(f"unknown sweep {kind!r} (choose from {', '.join(SWEEPS)})")
    if payload is not None and values is not None:
        fail("give --values or --payload, not both")
    default = {"payload": "0:6:0.5", "wind": "0:6:2", "cg": "0:0.04:0.02", "model": "0.8:1.2:0.1"}[kind]
    try:
        points = parse_range(values or payload or default)
    except ValueError as exc:
        fail(str(exc))
    if not 1 <= seeds <= 100 or not 1 <= jobs <= 16:
        fail("--seeds must be in [1, 100] and --jobs in [1, 16]")
    lo, hi = _SWEEP_RANGES[kind]
    unit, nominal = SWEEPS[kind]
    if any(not lo <= v <= hi for v in points):
        fail(f"{kind} values must be in [{lo:g}, {hi:g}] {unit}")
    if nominal not in points:
        points = [nominal, *points]  # every change is measured against the nominal flight
    if dask is not None and not dask.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        fail(f"bad --dask {dask!r}: a scheduler address like tcp://HOST:8786")
    m = _load_mission("tracking")
    if short:
        from flightctl.mission import Mission

        m = Mission("tracking-short", m.segments[:4])
    gains_path = _gains_path(gains, True)
    base = _sitl_spec(None, None, wind, None, 0)
    out = new_run_dir(out, "sweep")
    specs = sweep_specs(m, gains_path, out, points, seeds, base, kind=kind)
    where = f"on the Dask cluster at {dask}" if dask else f"{jobs} at a time"
    with _progress() as prog:
        task = prog.add_task(f"{len(specs)} SITL flights, {where}", total=len(specs))
        try:
            results = run_specs(specs, jobs=jobs, on_done=lambda r: prog.advance(task), dask_address=dask)
        except OSError as exc:  # no scheduler there
            fail(f"--dask {dask}: {exc}")
    summary = sweep_summary(results, kind)
    (out / "sweep.json").write_text(dumps(summary), encoding="utf-8")
    plot_sweep(summary, out / "sweep.png")
    for ctl, s in summary.items():
        changes = ", ".join(f"{v:g} {unit} {p:+.1f} %" for v, p in zip(s["values"], s["pct_change"]) if p is not None)
        console.print(f"{ctl}: {changes}")
    console.print(f"sweep: {out / 'sweep.json'}, plot {out / 'sweep.png'}")
    if as_json:
        print_json({"out": str(out), "flights": len(results), "sweep": kind, "summary": summary})


def register(app: typer.Typer) -> None:
    app.add_typer(mission_app, name="mission")

    @app.command("report")
    def report_command(
        run_dirs: list[Path] = typer.Argument(..., help="run folders (each with run.json and flight.csv or flight.mcap)"),
        out: Optional[Path] = typer.Option(None, help="output folder, new or empty (default runs/<time>-report)"),
        as_json: bool = typer.Option(False, "--json", help="print the report's paths and Table 4 as JSON on stdout"),
    ) -> None:
        """Plots and a markdown/HTML report of flown runs, with the paper's numbers beside them."""
        from flightctl.report import ReportError, load_run, table4, write_report

        try:
            runs = [load_run(p) for p in run_dirs]  # refuse a bad folder before creating anything
            folder = new_run_dir(out, "report")
            path = write_report(run_dirs, folder)
        except ReportError as exc:
            fail(str(exc))
        console.print(f"report: {path} and {path.with_suffix('.html')}")
        if as_json:
            print_json({"out": str(folder), "report": str(path), "html": str(path.with_suffix(".html")),
                        "runs": [{"folder": str(p), "label": r["label"], "controller": r["controller"],
                                  "exit_code": r["exit_code"], "metrics": r["metrics"]} for p, r in zip(run_dirs, runs)],
                        "table4": table4(runs)})

    @app.command("demo")
    def demo_command(
        out: Optional[Path] = typer.Option(None, help="output folder, new or empty (default runs/<time>-demo)"),
        jobs: int = typer.Option(2, help="parallel flights"),
        as_json: bool = typer.Option(False, "--json", help="print Table 4 and the report path as JSON on stdout"),
    ) -> None:
        """Start the SITL, fly the payload mission with RM-ISMC and PID, print Table 4 and the report path."""
        from flightctl.runs import SitlSpec

        gains_path = _gains_path(None, True)
        out = new_run_dir(out, "demo")
        report, t4, code = run_payload_campaign(_load_mission("tracking"), gains_path, out, SitlSpec(), 4.86, jobs)
        print_table4(t4)
        console.print(f"report: {report}")
        if as_json:
            print_json({"out": str(out), "report": str(report), "exit_code": code, "table4": t4})
        raise typer.Exit(code)
