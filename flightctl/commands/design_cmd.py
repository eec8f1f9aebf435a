"""``flightctl design``, ``flightctl sim`` and ``flightctl reproduce``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

# tables and markdown are for a human: stderr (stdout holds only --json's document)
from flightctl.commands.common import console
from flightctl.commands.common import fail, new_run_dir, print_json
from flightctl.control.base import CONTROLLERS
from flightctl.gains import GainsError, builtin_gains_names, load_gains

# the shipped gains files, listed from the package (a new file shows up in every help text)
_GAINS_HELP = "gains file: a path, or a shipped name (" + ", ".join(builtin_gains_names()) + ")"


def _load(path: Path):
    try:
        return load_gains(path)
    except GainsError as exc:
        fail(str(exc))


def _fmt_vec(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in np.ravel(v)) + "]"


def _poles_text(poles) -> str:
    return ", ".join(f"{re:.3f}" if abs(im) < 1e-12 else f"{re:.3f}{im:+.3f}j" for re, im in poles)


def register(app: typer.Typer) -> None:
    @app.command("design")
    def design_command(
        gains: Path = typer.Argument(..., help=_GAINS_HELP),
        as_json: bool = typer.Option(False, "--json", help="print the design as JSON"),
    ) -> None:
        """Derive K1, K2, G, the Kalman gain M and the ISMC gains from a gains file."""
        from flightctl.design import DesignError, design, design_summary

        g = _load(gains)
        try:
            s = design_summary(design(g))
        except DesignError as exc:
            fail(f"{gains}: {exc}")
        if as_json:
            print_json(s)
            return
        t = Table(title=f"RM-ISMC design: {g.name} at {g.loop_rate_hz:g} Hz")
        t.add_column("quantity")
        t.add_column("value")
        t.add_row("K1 (eq. 13)", f"{s['K1']:.4f}")
        t.add_row("K2 (eq. 12, least squares)", _fmt_vec(s["K2"]))
        t.add_row("eq. (12) residual", f"{s['reference_model']['eq12_residual']:.4f}")
        t.add_row("B_m = B3 K1", _fmt_vec(s["reference_model"]["B_m"]))
        t.add_row("reference-model poles", _poles_text(s["reference_model"]["poles"]))
        tuning = s.get("reference_tuning")
        if tuning:
            t.add_row("reference tuned (tune)",
                      f"k_m x {tuning['scale']:.3f}: a {tuning['step_mps']:g} m/s step asks {tuning['peak_u_rad']:.3f} of "
                      f"{tuning['limit_rad']:.3f} rad at {tuning['mass_kg']:g} kg, its t90 {tuning['t90_s']:.2f} s")
        law = s["law"]
        t.add_row("law", ("feed-forward" if law["feedforward"] else "the paper's (eq. 20)")
                  + (", hedged at the limit" if law["hedge"] else ""))
        if (s.get("delay") or {}).get("t_delay_s"):
            t.add_row("attitude dead time", f"{s['delay']['t_delay_s']:g} s ({s['delay']['periods']} periods + "
                      f"{s['delay']['fraction']:.2f}): the filter predicts with the commands in flight")
        t.add_row("Kalman gain M (4x2)", "\n".join(_fmt_vec(r) for r in s["M"]))
        t.add_row("Kalman filter", f"on {s['kalman']['designed_on']}; error radius {s['kalman']['error_dynamics_radius']:.4f}")
        t.add_row("S, S B_s", f"{_fmt_vec(s['ismc']['S'])}, {s['ismc']['S_B_s']:.4f}")
        t.add_row("sliding-dynamics poles", _poles_text(s["ismc"]["sliding_poles"]))
        t.add_row("switching authority c/|S B_s|", f"{s['ismc']['switching_authority_rad']:.3f} rad")
        chk = s["authority_check"]
        t.add_row(f"u_eq miss at {chk['max_speed_mps']:g} m/s",
                  ", ".join(f"{m:g} kg: {x:+.3f} rad" for m, x in zip(chk["masses_kg"], chk["u_eq_miss_rad"])))
        t.add_row("Method B: F (ours / paper)", f"{_fmt_vec(s['lqr_ismc']['F'])} / {_fmt_vec(s['lqr_ismc']['F_paper'])}")
        t.add_row("Method B: G", _fmt_vec(s["G"]))
        console.print(t)
        for w in s["warnings"]:
            console.print(f"[yellow]warning:[/yellow] {w}")

    @app.command("sim")
    def sim_command(
        gains: Path = typer.Argument(..., help=_GAINS_HELP),
        controller: str = typer.Option("rmismc", help=f"one of {', '.join(CONTROLLERS)}"),
        target: str = typer.Option("step:5", help="step:AMP[@T0], sine:AMP:PERIOD or square:AMP:PERIOD"),
        duration: float = typer.Option(15.0, help="simulated seconds"),
        mass: Optional[float] = typer.Option(None, help="simulated vehicle mass (kg); the controller keeps its design"),
        design_from: Optional[Path] = typer.Option(None, "--design-from", help="design the controller from this gains file instead"),
        plant: str = typer.Option("both", help="linear, quadratic or both"),
        estimator: str = typer.Option("kalman", help="kalman (measurements through the filter) or truth"),
        sensor_delay: float = typer.Option(0.0, help="pure velocity-measurement delay (s) instead of the v_d lag"),
        noise: str = typer.Option("0,0", help="measurement noise std: THETA_RAD,V_MPS"),
        seed: int = typer.Option(0),
        as_json: bool = typer.Option(False, "--json", help="print metrics and time series as JSON"),
        plot: Optional[Path] = typer.Option(None, help="write a PNG of the response"),
    ) -> None:
        """Simulate one axis at the loop rate on the linear and the quadratic-drag model."""
        from flightctl.design import design
        from flightctl.metrics import step_metrics
        from flightctl.simulate import PLANTS, parse_target, simulate

        g = _load(gains)
        ctl_gains = _load(design_from) if design_from else g
        if controller not in CONTROLLERS:
            fail(f"unknown controller {controller!r} (choose from {', '.join(CONTROLLERS)})")
        plants = PLANTS if plant == "both" else (plant,)
        if any(p not in PLANTS for p in plants):
            fail(f"unknown plant {plant!r} (linear, quadratic or both)")
        if mass is not None and not (0.05 <= mass <= 500):
            fail(f"--mass must be in [0.05, 500] kg (got {mass:g})")
        if not duration > 0 or duration > 3600:
            fail(f"--duration must be in (0, 3600] s (got {duration:g})")
        try:
            tgt = parse_target(target)
            noise_std = tuple(float(x) for x in noise.split(","))
            if len(noise_std) != 2 or min(noise_std) < 0:
                raise ValueError(f"bad --noise {noise!r}: use THETA_RAD,V_MPS, both >= 0")
            d = design(ctl_gains)
            plant_model = g.with_model(mass_kg=mass).model if mass is not None else g.model
            runs = {p: simulate(d, controller, tgt, duration, plant=p, plant_model=plant_model,
                                estimator=estimator, sensor_delay_s=sensor_delay, noise_std=noise_std, seed=seed)
                    for p in plants}
        except ValueError as exc:
            fail(str(exc))
        result = {p: {"meta": r.meta, "metrics": step_metrics(r.t_s, r.target_mps, r.v_mps, r.u_rad)}
                  for p, r in runs.items()}
        if plot:
            from flightctl.plots import compare_runs

            compare_runs(runs, f"{controller} on {g.name}, target {target}", plot)
        if as_json:
            for p, r in runs.items():
                result[p]["series"] = r.series()
            print_json(result)
            return
        t = Table(title=f"{controller}, target {target}, mass {plant_model.mass_kg:g} kg, design {ctl_gains.name}")
        t.add_column("metric")
        for p in plants:
            t.add_column(p)
        for key in result[plants[0]]["metrics"]:
            t.add_row(key, *(f"{result[p]['metrics'][key]:.4g}" for p in plants))
        console.print(t)

    @app.command("reproduce")
    def reproduce_command(
        gains: Path = typer.Option(Path("hexa960"), help="the paper's gains file; " + _GAINS_HELP),
        out: Optional[Path] = typer.Option(None, help="output folder for PNG, JSON and markdown (new or empty; "
                                           "default runs/<time>-reproduce)"),
        as_json: bool = typer.Option(False, "--json", help="print the results as JSON on stdout"),
    ) -> None:
        """Regenerate the paper's simulation results: Fig. 6-9, Table 3, Fig. 13."""
        from rich.markdown import Markdown

        from flightctl import reproduce

        g = _load(gains)
        folder = new_run_dir(out, "reproduce")
        rep = reproduce.run(g, folder)
        if as_json:
            print_json({"out": str(folder), **rep.results})
        else:
            console.print(Markdown(rep.markdown))
        console.print(f"wrote {folder}/reproduce.md, reproduce.json and the figures")
