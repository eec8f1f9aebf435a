"""``flightctl compare --px4``: RM-ISMC vs PID vs PX4's own velocity controller on a real PX4 SITL.

PX4 comes from ``FLIGHTCTL_PX4_SITL`` or ``../shared/px4-sih/start`` (see :mod:`flightctl.px4.sitl`);
each flight starts a fresh PX4 (SIH hexacopter) on instance ``--instance`` (ports 14540+N).
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Optional

import typer

from flightctl.builtin_missions import NAMES as MISSION_NAMES
from flightctl.commands.common import console, fail as _fail, new_run_dir, print_json
from flightctl.exits import ExitCode
from flightctl.gains import builtin_gains_names

_GAINS = ", ".join(builtin_gains_names())  # listed from the package: every shipped file, in every help text


def _px4_params(pairs: list[str]) -> dict:
    """``NAME=VALUE`` strings as PX4 boot parameters (an int or a float value); a malformed one fails in one line."""
    params: dict = {}
    for pair in pairs:
        name, sep, value = pair.partition("=")
        if not sep or not re.fullmatch(r"[A-Z][A-Z0-9_]{0,15}", name):
            _fail(f"--px4-param: expected NAME=VALUE with a PX4 parameter name (got {pair!r})")
        if name == "SIH_MASS":
            _fail("--px4-param: SIH_MASS is --mass")
        try:
            params[name] = int(value) if re.fullmatch(r"[+-]?\d+", value) else float(value)
        except ValueError:
            _fail(f"--px4-param: {name}'s value must be a number (got {value!r})")
        if isinstance(params[name], float) and not math.isfinite(params[name]):
            _fail(f"--px4-param: {name}'s value must be finite (got {value!r})")
    return params


def register(app: typer.Typer) -> None:
    @app.command("compare")
    def compare_command(
        px4: bool = typer.Option(False, "--px4", help="fly the comparison on a real PX4 SITL (SIH hexacopter)"),
        mission: Optional[str] = typer.Option(None, help="mission TOML file or a shipped mission ("
                                              + ", ".join(MISSION_NAMES) + "; default: 5 m/s steps on each axis, "
                                              "a diagonal, a sine, hover)"),
        mass: float = typer.Option(1.815, help="payload run: SIH_MASS in kg (nominal 1.0; 1.815 = +81.5 %); 0 skips it"),
        gains: Path = typer.Option(Path("px4_sih_hex"), help=f"gains file or shipped name ({_GAINS}) for RM-ISMC and "
                                   "the PID ([pid])"),
        out: Optional[Path] = typer.Option(None, help="folder for the report, plots, JSON and every flight "
                                           "(new or empty; default runs/<time>-px4-compare)"),
        controllers: str = typer.Option("rmismc,pid,px4", help="comma list of rmismc, pid, px4"),
        instance: int = typer.Option(4, help="PX4_INSTANCE (ports 14540+N); keep it free of other PX4s"),
        speed: float = typer.Option(4.0, help="PX4_SIM_SPEED_FACTOR (lockstep; flightctl paces on PX4's clock; lower it on a loaded machine)"),
        px4_param: list[str] = typer.Option([], "--px4-param", help="NAME=VALUE: a PX4 parameter every flight boots "
                                            "with (repeat for more), e.g. EKF2_ACC_NOISE=1.0"),
        as_json: bool = typer.Option(False, "--json", help="print the comparison (compare.json) on stdout"),
    ) -> None:
        """Fly the same velocity profile with RM-ISMC, PID and PX4's velocity controller, nominal and with payload."""
        import tomllib

        from rich.console import Console

        from flightctl.gains import GainsError, load_gains
        from flightctl.mission import MissionError, load_mission, resolve_mission
        from flightctl.px4 import compare as cmp
        from flightctl.px4 import missions
        from flightctl.px4.sitl import Px4Error, locate

        if not px4:
            _fail("only the PX4 comparison exists: add --px4 (the in-repo SITL has `flightctl mission`)")
        ctls = tuple(c.strip() for c in controllers.split(",") if c.strip())
        bad = [c for c in ctls if c not in cmp.CONTROLLERS]
        if bad or not ctls:
            _fail(f"--controllers: unknown {bad[0] if bad else '(empty)'} (choose from {', '.join(cmp.CONTROLLERS)})")
        if mass != 0 and not 0.3 <= mass <= 5.0:
            _fail(f"--mass must be 0 (no payload run) or in [0.3, 5] kg (got {mass:g})")
        if not 0 <= instance <= 9:
            _fail(f"--instance must be in [0, 9] (got {instance})")
        if not 1 <= speed <= 20:
            _fail(f"--speed must be in [1, 20] (got {speed:g})")
        params = _px4_params(px4_param)
        try:
            load_gains(gains)
            if mission is not None:
                mission_file = resolve_mission(mission)  # a file, or a shipped name as `fly --mission` takes
                load_mission(mission_file)
                doc = tomllib.loads(mission_file.read_text(encoding="utf-8"))
                doc.setdefault("name", mission_file.stem)
            else:
                doc = missions.COMPARE
        except (GainsError, MissionError) as exc:
            _fail(str(exc))
        source, why = locate()
        if source is None:
            _fail(why)
        out = new_run_dir(out, "px4-compare")
        masses = (cmp.NOMINAL_MASS_KG,) + ((mass,) if mass else ())
        spec = cmp.CompareSpec(out_dir=out, gains=gains, mission=doc, masses_kg=masses, controllers=ctls,
                               instance=instance, speed_factor=speed, px4_params=params)
        try:
            results = cmp.run_comparison(spec, progress=lambda s: console.print(f"[bold cyan]compare[/bold cyan] {s}"))
        except Px4Error as exc:
            _fail(str(exc))
        # the tables are for a human: stderr, as wide as they are (stdout holds only --json's document)
        wide = Console(stderr=True, width=180)
        for t in cmp.rich_tables(results, spec):
            wide.print(t)
        for v in results["verdict"]:
            wide.print(f"- {v}")
        console.print(f"wrote {out}/report.md, compare.json, figures.png, velocity_*.png")
        if as_json:
            print_json({"out": str(out)} | results)
        failed = [(f"{m}/{c}", r["exit_code"]) for m, runs in results["runs"].items() for c, r in runs.items()
                  if r["exit_code"] != 0]
        if failed:
            console.print(f"flights that did not end cleanly: {', '.join(name for name, _ in failed)}")
            raise typer.Exit(int(failed[0][1]))


    @app.command("px4-identify")
    def px4_identify_command(
        gains: Path = typer.Option(Path("px4_sih_hex"), help=f"base gains file or shipped name ({_GAINS}; tunables; "
                                   "flies the excitation)"),
        out: Optional[Path] = typer.Option(None, help="folder for the designed gains file, the ULog, figure and JSON "
                                           "(new or empty; default runs/<time>-px4-identify)"),
        mass: float = typer.Option(1.0, help="vehicle mass (kg): SIH_MASS for the flight and C_v = D m / 2"),
        instance: int = typer.Option(4, help="PX4_INSTANCE (ports 14540+N)"),
        speed: float = typer.Option(5.0, help="PX4_SIM_SPEED_FACTOR"),
        as_json: bool = typer.Option(False, "--json", help="print the identified model and design as JSON on stdout"),
    ) -> None:
        """The paper's pipeline on PX4: excitation flight, identify PX4's ULog, design (raise c if short of authority)."""
        from flightctl.gains import GainsError, load_gains
        from flightctl.jsonio import dumps
        from flightctl.px4 import pipeline
        from flightctl.px4.sitl import Px4Error, Px4Sitl, locate

        try:
            base = load_gains(gains)
        except GainsError as exc:
            _fail(str(exc))
        if locate()[0] is None:
            _fail(locate()[1])
        folder = new_run_dir(out, "px4-identify")
        designed = folder / f"{base.name}.toml"
        params = {} if abs(mass - 1.0) < 1e-9 else {"SIH_MASS": mass}
        try:
            with Px4Sitl(instance=instance, speed_factor=speed, params=params, run_dir=folder / "px4") as px4:
                console.print("px4-identify: flying the excitation on a fresh PX4")
                ulog, _ = pipeline.fly_excitation(px4, folder, gains)
        except (Px4Error, RuntimeError) as exc:
            _fail(str(exc), ExitCode.NOT_FLOWN)
        console.print(f"px4-identify: identifying {ulog}")
        try:
            doc = pipeline.identify(ulog, gains, designed, mass, plot=folder / "identify.png")
        except RuntimeError as exc:
            _fail(str(exc))
        info = pipeline.raise_c_for_authority(designed)
        (folder / "identify.json").write_text(dumps({"identify": doc, "design": info}), encoding="utf-8")
        result = {"out": str(folder), "gains": str(designed), "ulog": str(ulog), "model": doc["model"], "design": info}
        if as_json:
            print_json(result)
        else:
            console.print(f"designed gains: {designed} (model {doc['model']})")
