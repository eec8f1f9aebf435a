"""``flightctl faults run|list``: fly the fault scenarios on the SITL and report what the vehicle did."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import typer

from flightctl.commands.common import console, fail, new_run_dir, print_json
from flightctl.control.base import CONTROLLERS
from flightctl.exits import ExitCode
from flightctl.gains import builtin_gains_names

faults_app = typer.Typer(help="Fault scenarios (faults/*.toml): a bad day, replayed on the SITL.", no_args_is_help=True,
                         rich_markup_mode=None)


def shipped_scenario_names() -> tuple[str, ...]:
    """The fault scenarios the package ships (faults/ installs as flightctl.builtin_faults), for
    help texts: globbed here, not through fault_campaign, which would load the runtime
    (flightctl.runs) for every command line."""
    import flightctl.builtin_faults as pkg

    return tuple(sorted(p.stem for p in Path(pkg.__file__).resolve().parent.glob("*.toml")))


@faults_app.command("list")
def faults_list(as_json: bool = typer.Option(False, "--json", help="as JSON on stdout")) -> None:
    """The shipped scenarios and what each does."""
    from flightctl.fault_campaign import FaultScenarioError, load, scenario_paths

    rows = []
    for path in scenario_paths([], True):
        try:
            scenario, flight = load(path)
        except FaultScenarioError as exc:
            fail(str(exc))
        rows.append({"name": scenario.name, "file": str(path), "description": scenario.description,
                     "kinds": sorted({f.kind for f in scenario.faults}), "flight": flight})
    if as_json:
        print_json(rows)
        return
    for r in rows:
        console.print(f"{r['name']:<22} {', '.join(r['kinds']):<40} {r['description']}")


@faults_app.command("run")
def faults_run(
    scenarios: list[str] = typer.Argument(None, help="scenario files or shipped names ("
                                          + ", ".join(shipped_scenario_names()) + "; `flightctl faults list`)"),
    all_: bool = typer.Option(False, "--all", help="every shipped scenario"),
    controllers: Optional[str] = typer.Option(None, "--controllers", help="comma list of controllers to fly each "
                                              f"scenario with ({', '.join(CONTROLLERS)}; default rmismc,pid)"),
    # the old spelling, before `--controllers` meant a comma list in every command (compare's too)
    controller_alias: Optional[str] = typer.Option(None, "--controller", hidden=True),
    gains: Optional[Path] = typer.Option(None, help="gains file or shipped name ("
                                         + ", ".join(builtin_gains_names()) + "; default sitl_hexa960)"),
    jobs: int = typer.Option(2, help="parallel SITL flights"),
    dask: Optional[str] = typer.Option(None, help="fly on a dask.distributed cluster (tcp://HOST:8786)"),
    seed: int = typer.Option(0, help="SITL seed (noise, gusts, the faults' random streams)"),
    out: Optional[Path] = typer.Option(None, help="report folder, new or empty (default runs/<time>-faults)"),
    as_json: bool = typer.Option(False, "--json", help="print every flight's outcome as JSON on stdout"),
) -> None:
    """Fly each scenario in lockstep; write faults.md/.html/.png: exit, errors, altitude loss, safe end."""
    from flightctl.campaigns import run_specs
    from flightctl.commands.mission_cmd import _gains_path, _progress
    from flightctl.fault_campaign import (FaultScenarioError, fault_specs, outcome, scenario_paths, with_growth,
                                          write_report)

    if bool(scenarios) == all_:
        fail("give scenario files or names, or --all")
    if controller_alias is not None and controllers is not None:
        fail("give --controllers once (--controller is its old spelling)")
    controllers = next(c for c in (controllers, controller_alias, "rmismc,pid") if c is not None)
    ctls = tuple(c.strip() for c in controllers.split(",") if c.strip())
    bad = [c for c in ctls if c not in CONTROLLERS]
    if bad or not ctls:
        fail(f"--controllers: unknown {bad[0] if bad else '(empty)'} (choose from {', '.join(CONTROLLERS)})")
    if not 1 <= jobs <= 16:
        fail("--jobs must be in [1, 16]")
    gains_path = _gains_path(gains, True)
    try:  # every scenario read before the run's folder is made: a bad file leaves no empty run behind
        paths = scenario_paths(scenarios or [], all_)
        specs = fault_specs(paths, ctls, gains_path, Path(), seed)
    except FaultScenarioError as exc:
        fail(str(exc))
    folder = new_run_dir(out, "faults")
    specs = [dataclasses.replace(s, out_dir=folder / s.out_dir) for s in specs]
    with _progress() as prog:
        task = prog.add_task(f"{len(specs)} faulted SITL flights", total=len(specs))
        results = run_specs(specs, jobs=jobs, on_done=lambda r: prog.advance(task), dask_address=dask)
    outcomes = with_growth([outcome(r, s) for r, s in zip(results, specs)])
    report = write_report(outcomes, folder)
    unsafe = [f"{o['scenario']}/{o['controller']}" for o in outcomes if not (o["safe"] and o["record_complete"])]
    for o in outcomes:
        console.print(f"{o['scenario']:<22} {o['controller']:<9} exit {o['exit_code']} {o['exit_reason'][:60]:<60} "
                      f"safe {'yes' if o['safe'] else 'NO'}")
    console.print(f"report: {report}")
    if as_json:
        print_json({"out": str(folder), "report": str(report), "flights": outcomes, "unsafe": unsafe})
    if unsafe:
        console.print(f"not safe or record incomplete: {', '.join(unsafe)}")
        raise typer.Exit(int(ExitCode.CHECK_FAILED))


def register(app: typer.Typer) -> None:
    app.add_typer(faults_app, name="faults")

    @app.command("soak")
    def soak_command(
        minutes: float = typer.Option(5.0, help="simulated minutes of mission to fly"),
        seed: int = typer.Option(0, help="seed of the commands, the faults and the SITL"),
        controller: str = typer.Option("rmismc", help=f"one of {', '.join(CONTROLLERS)}"),
        out: Optional[Path] = typer.Option(None, help="folder for every flight, new or empty (default runs/<time>-soak)"),
        as_json: bool = typer.Option(False, "--json", help="print the soak's summary as JSON on stdout"),
    ) -> None:
        """Random targets and random survivable faults for a long lockstep flight; invariants on every tick."""
        from flightctl.soak import soak

        if not 0.1 <= minutes <= 600:
            fail(f"--minutes must be in [0.1, 600] (got {minutes:g})")
        if controller not in CONTROLLERS:
            fail(f"unknown controller {controller!r} (choose from {', '.join(CONTROLLERS)})")
        folder = new_run_dir(out, "soak")
        result = soak(minutes, seed, folder, controller=controller, say=console.print)
        (folder / "soak.json").write_text(__import__("flightctl.jsonio").jsonio.dumps(result), encoding="utf-8")
        console.print(f"soak: {result['mission_s']:.0f} s of mission in {len(result['flights'])} flights, "
                      f"{result['ticks']} ticks, {result['violations']} invariant violations; {folder / 'soak.json'}")
        if as_json:
            print_json({"out": str(folder)} | result)
        if result["violations"]:
            raise typer.Exit(int(ExitCode.CHECK_FAILED))
