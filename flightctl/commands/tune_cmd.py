"""``flightctl tune`` (identify, design and verify a vehicle in one command) and ``flightctl gains new``.

Thin: options checked in one line each, then :func:`flightctl.tune.session.run_tune` flies and
:mod:`flightctl.tune.report` writes. Exit codes (flightctl/exits.py): 0 verified; 6 the flights
flew but the tune refused them (the vehicle did not hold its position, a fit below its bounds)
or the verification disagreed with the prediction (gains written, marked UNVERIFIED); 1, 3, 4,
5 a phase ended by a failsafe, a take-over, a vehicle that would not fly, an internal error
(what was recorded is kept); 2 bad input.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flightctl.commands.common import console, fail, new_run_dir, print_json
from flightctl.gains import builtin_gains_names


def register(app: typer.Typer) -> None:
    app.command("tune")(tune_command)
    gains_app = typer.Typer(help="gains files: a starting point for a new vehicle", no_args_is_help=True)
    gains_app.command("new")(gains_new_command)
    app.add_typer(gains_app, name="gains")


def gains_new_command(
    mass: float = typer.Option(..., "--mass", help="the vehicle's take-off mass (kg)"),
    out: Path = typer.Option(..., "--out", help="the gains file to write (must not exist)"),
    max_speed: float = typer.Option(3.0, help="the fastest the vehicle must fly (m/s)"),
    max_tilt: float = typer.Option(0.35, help="tilt limit (rad; [ismc] u_max_rad)"),
    payload: float = typer.Option(0.0, help="payload the design must cover on top of --mass (kg)"),
    max_distance: float = typer.Option(50.0, help="the leash: how far from where flightctl took control (m)"),
) -> None:
    """Write a conservative starting gains file for an unidentified vehicle (the --base of a first tune)."""
    from flightctl.gains import dump_gains
    from flightctl.tune.starting import starting_gains, starting_header

    if out.exists():
        fail(f"--out {out}: already exists (a run never overwrites an earlier one; choose a new file)")
    try:
        g = starting_gains(mass, max_speed, max_tilt, payload, max_distance, name=out.stem or "new_vehicle")
    except ValueError as exc:
        fail(str(exc))
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        dump_gains(g, out, header=starting_header(g))
    except OSError as exc:
        fail(f"{out}: cannot write ({exc.strerror or exc})")
    console.print(f"starting gains written to {out}: run `flightctl tune --base {out} ...` to identify the vehicle")


def tune_command(
    connect: Optional[str] = typer.Option(None, help="the vehicle's MAVLink URL (as fly --connect)"),
    log: Optional[Path] = typer.Option(None, "--log", help="identify from this log (a PX4 ULog or a flight record) "
                                       "instead of flying the excitation; the verification is flown only with "
                                       "--connect or --sitl"),
    sitl: bool = typer.Option(False, "--sitl", help="start the project's SITL and tune it (lockstep)"),
    vehicle: Optional[str] = typer.Option(None, help="--sitl: the vehicle file or packaged name (default hexa960)"),
    seed: int = typer.Option(0, help="--sitl: the simulation's seed"),
    mass: float = typer.Option(..., "--mass", help="the vehicle's mass (kg) as flown"),
    takeoff: Optional[float] = typer.Option(None, help="arm, take off to this altitude (m) and land at the end"),
    land: bool = typer.Option(True, help="--takeoff: land at the end (--no-land: hand back to the autopilot's hold, "
                              "airborne)"),
    engage: str = typer.Option("auto", help="auto (with --takeoff, or an airborne vehicle) or pilot: each phase "
                               "waits for the pilot to select OFFBOARD; flightctl never arms, never lands"),
    base: Optional[Path] = typer.Option(None, help="starting gains (tunables, envelope): a path or a shipped name ("
                                        + ", ".join(builtin_gains_names()) + "); default `gains new --mass`"),
    speed: Optional[float] = typer.Option(None, help="excitation and verification speed (m/s; default min(3, "
                                          "envelope max speed))"),
    max_tilt: Optional[float] = typer.Option(None, help="tilt limit of flightctl's phases (rad; default the "
                                             "base file's u_max_rad)"),
    clock: Optional[str] = typer.Option(None, help="wall, vehicle or lockstep (default: lockstep with --sitl, else "
                                        "wall)"),
    connect_timeout: float = typer.Option(30.0, help="seconds to wait for the vehicle in each phase"),
    out: Optional[Path] = typer.Option(None, "--out", help="the tune's folder (new or empty; default "
                                       "runs/<time>-tune)"),
    as_json: bool = typer.Option(False, "--json", help="print the tune's document as JSON on stdout"),
) -> None:
    """Tune a new airframe: excite, identify, design, verify; write DIR/gains.toml and a report."""
    from flightctl.exits import ExitCode
    from flightctl.gains import GainsError, load_gains, resolve_gains
    from flightctl.mavlink.link import LinkError, parse_url
    from flightctl.tune.starting import starting_gains

    if connect is not None and sitl:
        fail("give --connect URL (a vehicle) or --sitl (the project's SITL), not both")
    if connect is None and not sitl and log is None:
        fail("give --connect URL (a vehicle), --sitl (the project's SITL) or --log FILE (a flight flown before)")
    if log is not None and not log.is_file():
        fail(f"--log {log}: no such file")
    if vehicle is not None and not sitl:
        fail("--vehicle is the SITL's vehicle file: it needs --sitl")
    if engage not in ("auto", "pilot"):
        fail(f"--engage must be auto or pilot (got {engage!r})")
    if engage == "pilot" and takeoff is not None:
        fail("--takeoff arms and takes off: with --engage pilot the pilot does (give one or the other)")
    if sitl and engage == "auto" and takeoff is None:
        fail("--sitl starts on the ground: give --takeoff ALT")
    if takeoff is not None and not 1.0 <= takeoff <= 100.0:
        fail(f"--takeoff must be in [1, 100] m (got {takeoff:g})")
    if not 0.05 <= mass <= 500.0:
        fail(f"--mass must be in [0.05, 500] kg (got {mass:g})")
    if speed is not None and not 0.5 <= speed <= 10.0:
        fail(f"--speed must be in [0.5, 10] m/s (got {speed:g})")
    if max_tilt is not None and not 0.05 <= max_tilt <= 1.0:
        fail(f"--max-tilt must be in [0.05, 1.0] rad (got {max_tilt:g})")
    clock = clock or ("lockstep" if sitl else "wall")
    if clock not in ("wall", "vehicle", "lockstep"):
        fail(f"--clock must be wall, vehicle or lockstep (got {clock!r})")
    try:
        if connect is not None:
            parse_url(connect)
        if base is not None:
            base_path = resolve_gains(base)
            base_gains, base_source = load_gains(base_path), str(base_path)
        else:
            base_gains, base_source = starting_gains(mass), f"flightctl gains new --mass {mass:g}"
    except (GainsError, LinkError) as exc:
        fail(str(exc))
    except ValueError as exc:
        fail(str(exc))
    if sitl and vehicle is not None:
        from sitl.physics.config import load_vehicle

        try:
            load_vehicle(vehicle)
        except Exception as exc:  # the SITL's own one-line refusal
            fail(f"--vehicle {vehicle}: {str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__}")
    run_dir = new_run_dir(out, "tune")
    code = _tune(connect, sitl, vehicle, seed, mass, takeoff, engage, base_gains, base_source, speed, max_tilt, clock,
                 connect_timeout, run_dir, as_json, land, log)
    raise typer.Exit(int(code if code is not None else ExitCode.INTERNAL_ERROR))


def _tune(connect, sitl, vehicle, seed, mass, takeoff, engage, base_gains, base_source, speed, max_tilt, clock,
          connect_timeout, run_dir: Path, as_json: bool, land: bool = True, log: Path | None = None) -> int:
    from contextlib import nullcontext

    from flightctl.exits import ExitCode
    from flightctl.mission import MissionError
    from flightctl.tune.report import write_outputs
    from flightctl.tune.session import TuneOptions, run_tune

    if sitl:
        from sitl.runner import FLIGHT_LOCKSTEP_TIMEOUT_S, SitlProcess

        extra = ["--vehicle", vehicle] if vehicle else []
        ctx = SitlProcess(speed="max", lockstep=True, gcs=False, extra_args=extra,
                          lockstep_timeout_s=FLIGHT_LOCKSTEP_TIMEOUT_S, seed=seed)
    else:
        ctx = nullcontext()
    with ctx as proc:
        url = proc.pymavlink_url if sitl else (connect or "")
        opt = TuneOptions(url=url, out_dir=run_dir, base=base_gains, base_source=base_source, mass_kg=mass,
                          takeoff_alt_m=takeoff, engage=engage, clock=clock, speed_mps=speed, max_tilt_rad=max_tilt,
                          connect_timeout_s=connect_timeout, land=land, log=log,
                          vehicle=f"SITL {vehicle or 'hexa960'} (seed {seed})" if sitl else (connect or f"log {log}"))
        try:
            res = run_tune(opt, console=console, write=lambda r: write_outputs(opt, r, figures=False))
        except MissionError as exc:  # the leash refused a profile: nothing flown beyond it
            fail(str(exc))
    doc = write_outputs(opt, res)
    if as_json:
        print_json(doc)
    verdict = "verified" if doc["verified"] else "NOT verified"
    if res.exit_code == ExitCode.USAGE:  # a log that cannot be tuned on: bad input, one line
        fail(res.reason)
    console.print(f"tune: {verdict} (exit {res.exit_code}): {res.reason}; flight time {doc['flight_time_s']:.0f} s; "
                  f"{run_dir}")
    return res.exit_code
