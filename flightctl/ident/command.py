"""``flightctl identify``: from a flight log to a gains file (the paper's step 1).

Thin: parse options, read the log (:mod:`flightctl.ident.logs`), fit
(:mod:`flightctl.ident.identify`), print, write the gains file and the figure. Every expected
failure is one line on stderr and exit code 2.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Any, Optional

import numpy as np
import typer

from flightctl.commands.common import fail, print_json
from flightctl.gains import builtin_gains_names

DEFAULT_GAINS = Path("hexa960")  # a shipped gains file, found from any directory


class _Refused(Exception):
    """Internal: stop with a one-line message and exit code 2."""


def _fmt(x: float, ci: float | None = None, digits: int = 3) -> str:
    if ci is None:
        return f"{x:.{digits}g}"
    ci_text = "inf" if not math.isfinite(ci) else f"{ci:.2g}"
    return f"{x:.{digits}g} +/- {ci_text}"


def _result_dict(r: Any) -> dict[str, Any]:
    """JSON-ready summary of an AxisResult (no arrays)."""
    a, ad, v = r.attitude, r.attitude_delayed, r.velocity

    def quality(q: Any) -> dict[str, float]:
        return {"rmse": q.rmse, "nrmse": q.nrmse, "r2": q.r2, "n_samples": q.n_samples}

    out: dict[str, Any] = {
        "axis": r.axis,
        "attitude": {
            "k_att": a.k_att, "k_att_ci95": a.k_att_ci95, "t_att_s": a.t_att_s, "t_att_ci95_s": a.t_att_ci95_s,
            "quality": quality(a.quality), "n_windows": a.n_windows, "excitation_rad": a.excitation_rad,
            "windows_s": [[float(r.signals.t_s[w.i0]), float(r.signals.t_s[w.i1 - 1])] for w in r.attitude_windows],
        },
        "attitude_with_delay": {
            "k_att": ad.k_att, "t_att_s": ad.t_att_s, "delay_s": ad.delay_s, "k_att_ci95": ad.k_att_ci95,
            "t_att_ci95_s": ad.t_att_ci95_s, "delay_ci95_s": ad.delay_ci95_s, "quality": quality(ad.quality),
        },
        "velocity": None,
        "velocity_error": r.velocity_error,
        "warnings": list(r.warnings),
    }
    if v is not None:
        out["velocity"] = {
            "drag_per_s": v.drag_per_s, "drag_ci95_per_s": v.drag_ci95_per_s, "c_v": v.c_v, "c_v_ci95": v.c_v_ci95,
            "mass_kg": v.mass_kg, "t_d_s": v.t_d_s, "t_d_ci95_s": v.t_d_ci95_s,
            "bias_rad": list(v.bias_rad), "quality": quality(v.quality), "n_windows": v.n_windows,
            "excitation_mps": v.excitation_mps,
            "windows_s": [[float(r.signals.t_s[w.i0]), float(r.signals.t_s[w.i1 - 1])] for w in r.velocity_windows],
        }
    return out


def _print_table(results: list[Any], source: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"identified from {Path(source).name}", show_lines=False)
    for col in ("axis", "parameter", "value +/- 95 %", "unit", "fit quality"):
        table.add_column(col)
    for r in results:
        a, ad, v = r.attitude, r.attitude_delayed, r.velocity
        q = a.quality
        att_q = f"R2 {q.r2:.3f}, NRMSE {q.nrmse:.3f}, RMSE {math.degrees(q.rmse):.2f} deg, {a.n_windows} win"
        table.add_row(r.axis, "K_att", _fmt(a.k_att, a.k_att_ci95), "-", att_q)
        table.add_row("", "T_att", _fmt(a.t_att_s, a.t_att_ci95_s), "s", "")
        qd = ad.quality
        table.add_row("", "with delay: K_att / T_att / tau",
                      f"{ad.k_att:.3g} / {ad.t_att_s:.3g} / {_fmt(ad.delay_s, ad.delay_ci95_s)}", "- / s / s",
                      f"R2 {qd.r2:.3f} (diagnostic, not in eq. 5)")
        if v is not None:
            qv = v.quality
            vel_q = f"R2 {qv.r2:.3f}, NRMSE {qv.nrmse:.3f}, RMSE {qv.rmse:.3f} m/s, {v.n_windows} win"
            table.add_row("", "2 C_v / m", _fmt(v.drag_per_s, v.drag_ci95_per_s), "1/s", vel_q)
            table.add_row("", f"C_v (m = {v.mass_kg:g} kg)", _fmt(v.c_v, v.c_v_ci95), "kg/s", "")
            table.add_row("", "t_d", _fmt(v.t_d_s, v.t_d_ci95_s), "s", "")
        else:
            table.add_row("", "C_v, t_d", "not fitted", "", r.velocity_error or "--attitude-only")
    # a human's table: stderr (stdout holds only --json's document)
    Console(stderr=True, width=160).print(table)


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def _write_gains(base: Any, base_path: Path, out: Path, model: dict[str, float], mass_kg: float, results: list[Any], source: str, notes: list[str]) -> None:
    from flightctl.gains import GainsError, dump_gains, gains_from_dict, gains_to_dict

    axes = "+".join(r.axis for r in results)
    new = base.with_model(mass_kg=mass_kg, **model)
    kept = [k for k in ("c_v", "t_d_s") if k not in model]
    desc = f"model identified by flightctl identify from {Path(source).name} (axis {axes}); tunables from {base_path.name}"
    if kept:
        desc += f"; {', '.join(kept)} kept from {base_path.name}"
    new = dataclasses.replace(new, name=out.stem, description=desc)
    try:
        gains_from_dict(gains_to_dict(new), str(out))  # the same checks load_gains applies
    except GainsError as exc:
        raise _Refused(f"fitted model not usable: {exc}") from None
    header = [
        f"Identified by `flightctl identify` from {source}.",
        f"Model [model] fitted (axes {axes}, inverse-variance weighted mean); every other section copied from {base_path}:",
        "those tunables were designed for the base model, so re-run the design for this one.",
        ("K_att, T_att and t_delay_s from the dead-time fit (the design models the delay)." if model.get("t_delay_s")
         else "K_att, T_att from the first-order fit (the dead time lumped into T_att; --delay writes the dead-time fit)."),
    ]
    for r in results:
        a, ad, v = r.attitude, r.attitude_delayed, r.velocity
        line = (f"axis {r.axis}: K_att {a.k_att:.4f} +/- {a.k_att_ci95:.2g}, T_att {a.t_att_s:.4f} +/- {a.t_att_ci95_s:.2g} s"
                f" (R2 {a.quality.r2:.3f}; with delay: K {ad.k_att:.3f} T {ad.t_att_s:.3f} s tau {ad.delay_s:.3f} s)")
        header.append(line)
        if v is not None:
            header.append(f"axis {r.axis}: 2Cv/m {v.drag_per_s:.4f} +/- {v.drag_ci95_per_s:.2g} 1/s, C_v {v.c_v:.4f} kg/s,"
                          f" t_d {v.t_d_s:.4f} +/- {v.t_d_ci95_s:.2g} s (R2 {v.quality.r2:.3f})")
    header += [f"warning: {n}" for n in notes]
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        dump_gains(new, out, header="\n".join(header))
    except OSError as exc:
        raise _Refused(f"{out}: cannot write ({exc.strerror or exc.__class__.__name__})") from None


def identify_command(
    log: Path = typer.Argument(..., help="PX4 ULog (.ulg) or flightctl flight record (flight.csv or flight.mcap)", show_default=False),
    axis: str = typer.Option("both", "--axis", help="x (pitch -> forward), y (roll -> right), both, or z (the "
                             "collective -> climb rate: writes [vertical])"),
    t_from_s: Optional[float] = typer.Option(None, "--from", help="start of the data to use (s since the log's first sample)"),
    t_to_s: Optional[float] = typer.Option(None, "--to", help="end of the data to use (s since the log's first sample)"),
    gains: Optional[Path] = typer.Option(None, "--gains", help="base gains file: a path, or a shipped name ("
                                         + ", ".join(builtin_gains_names()) + f"; default {DEFAULT_GAINS})"),
    mass_kg: Optional[float] = typer.Option(None, "--mass", help="vehicle mass (kg) for C_v = D m / 2 (default: base file)"),
    out: Optional[Path] = typer.Option(None, "--out", help="write a gains file with the identified model"),
    plot: Optional[Path] = typer.Option(None, "--plot", help="write the Fig. 4 style figure (png, pdf, ...)"),
    as_json: bool = typer.Option(False, "--json", help="print the results as JSON instead of a table"),
    velocity_source: Optional[str] = typer.Option(None, "--velocity-source", help="ULog velocity: local "
                                                  "(vehicle_local_position, the default) or gps (as `fly "
                                                  "--velocity-source`)"),
    # the old spelling: `--velocity` is a target in `fly`, so here it is only a hidden alias
    velocity_alias: Optional[str] = typer.Option(None, "--velocity", hidden=True),
    attitude_only: bool = typer.Option(False, "--attitude-only", help="fit K_att, T_att only; keep C_v, t_d of the base file"),
    delay: Optional[bool] = typer.Option(None, "--delay/--no-delay", help="write the attitude loop's dead-time fit "
                                         "(K_att, T_att and t_delay_s) instead of the first-order one "
                                         "(default: when the base file models a dead time)"),
) -> None:
    """Fit the velocity model (K_att, T_att, C_v, t_d) from a flight log and write a gains file."""
    try:
        if velocity_alias is not None and velocity_source is not None:
            raise _Refused("give --velocity-source once (--velocity is its old spelling)")
        source = next(v for v in (velocity_source, velocity_alias, "local") if v is not None)
        _run(log, axis, t_from_s, t_to_s, gains, mass_kg, out, plot, as_json, source, attitude_only, delay)
    except _Refused as exc:
        fail(str(exc))


def _run(log: Path, axis: str, t_from_s: float | None, t_to_s: float | None, gains: Path | None, mass_kg: float | None,
         out: Path | None, plot: Path | None, as_json: bool, velocity: str, attitude_only: bool,
         delay: bool | None = None) -> None:
    from flightctl.gains import GainsError, load_gains, resolve_gains
    from flightctl.ident.identify import IdentError, combined_model, identify_axis
    from flightctl.ident.logs import VELOCITY_SOURCES, LogError, read_flight

    if axis not in ("x", "y", "both", "z"):
        raise _Refused(f"--axis must be x, y, both or z (got {axis!r})")
    if velocity not in VELOCITY_SOURCES:
        raise _Refused(f"--velocity-source must be {' or '.join(VELOCITY_SOURCES)} (got {velocity!r})")
    if t_from_s is not None and t_to_s is not None and t_to_s <= t_from_s:
        raise _Refused(f"--to ({t_to_s:g}) must be after --from ({t_from_s:g})")
    if mass_kg is not None and not (math.isfinite(mass_kg) and mass_kg > 0):
        raise _Refused(f"--mass must be > 0 kg (got {mass_kg:g})")
    if out is not None and out.exists():
        raise _Refused(f"--out {out}: already exists (a run never overwrites an earlier one; choose a new file)")
    try:
        base_path = resolve_gains(gains if gains is not None else DEFAULT_GAINS)
        base = load_gains(base_path)
    except GainsError as exc:
        raise _Refused(str(exc)) from None
    mass = mass_kg if mass_kg is not None else base.model.mass_kg
    with_delay = base.model.t_delay_s > 0 if delay is None else delay
    g = base.model.gravity_mps2
    try:
        data = read_flight(log, base.loop_rate_hz, velocity)
    except LogError as exc:
        raise _Refused(str(exc)) from None
    if axis == "z":
        _run_vertical(log, data, base, base_path, mass, t_from_s, t_to_s, out, plot, as_json)
        return
    axes = ["x", "y"] if axis == "both" else [axis]
    try:
        results = [identify_axis(data, a, mass, g, t_from_s, t_to_s, not attitude_only) for a in axes]
    except IdentError as exc:
        raise _Refused(f"{log}: {exc}") from None

    notes = list(data.notes) + [w for r in results for w in r.warnings]
    refused = [r.velocity_error for r in results if r.velocity_error]
    if as_json:
        doc = {"log": str(log), "mass_kg": mass, "gravity_mps2": g, "axes": [_result_dict(r) for r in results],
               "model": combined_model(results, with_delay) if not refused else None, "notes": notes,
               "error": (refused[0] + "; use --attitude-only to fit the attitude loop alone") if refused else None}
        print_json(doc)
    else:
        _print_table(results, str(log))
    for n in notes:
        _warn(n)
    if refused:
        # the velocity half of the model is missing: do not write a half-identified gains file
        raise _Refused(f"{log}: {refused[0]}; use --attitude-only to fit the attitude loop alone")
    if plot is not None:
        from flightctl.ident.plot import plot_identification

        try:
            plot_identification(results, plot, data.dt_s, g, title=f"flightctl identify: {Path(str(log)).name}")
        except (OSError, ValueError) as exc:
            raise _Refused(f"{plot}: cannot write the figure ({exc})".splitlines()[0]) from None
        if not as_json:
            print(f"figure written to {plot}", file=sys.stderr)
    if out is not None:
        model = combined_model(results, with_delay)
        if not with_delay:
            model["t_delay_s"] = 0.0  # the first-order fit lumps the dead time into T_att
        _write_gains(base, base_path, out, model, mass, results, str(log), notes)
        if not as_json:
            print(f"gains written to {out}", file=sys.stderr)


def _run_vertical(log: Path, data: Any, base: Any, base_path: Path, mass: float, t_from_s: float | None,
                  t_to_s: float | None, out: Path | None, plot: Path | None, as_json: bool) -> None:
    """``--axis z``: the collective-to-climb-rate model (:mod:`flightctl.ident.vertical`) into ``[vertical]``."""
    from flightctl.gains import GainsError, VerticalParams, dump_gains, gains_from_dict, gains_to_dict
    from flightctl.ident.identify import time_mask
    from flightctl.ident.vertical import VerticalIdentError, collective, fit_vertical

    if data.vd_mps is None or data.thrust_norm is None or data.hover_thrust is None:
        raise _Refused(f"{log}: no vertical signals (a record's vd_mps, thrust_norm and hover_thrust; a ULog's "
                       "vehicle_local_position.vz and vehicle_thrust_setpoint)")
    mask = data.airborne & time_mask(data.t_s, t_from_s, t_to_s)
    # one hover thrust for the flight (the runtime's and PX4's estimates move while they learn it):
    # what it misses, k_thrust and u0 take up
    hover = float(np.nanmedian(data.hover_thrust[mask])) if np.any(np.isfinite(data.hover_thrust[mask])) else math.nan
    if not 0.0 < hover < 1.0:
        raise _Refused(f"{log}: no hover thrust in the log's airborne part")
    u = collective(data.thrust_norm, data.roll_rad, data.pitch_rad, hover)
    try:
        fit = fit_vertical(data.t_s, u, -data.vd_mps, mask, base.model.t_d_s, data.dt_s, base.model.gravity_mps2)
    except VerticalIdentError as exc:
        raise _Refused(f"{log}: {exc}") from None
    ci = fit.ci95
    doc = {"log": str(log), "axis": "z", "mass_kg": mass, "hover_thrust": hover,
           "vertical": {"k_thrust": fit.k_thrust, "t_thrust_s": fit.t_thrust_s, "drag_per_s": fit.drag_per_s,
                        "c_v": fit.c_v(mass), "t_delay_s": fit.delay_s, "u0": fit.u0, "t_d_s": fit.t_d_s,
                        "ci95": ci, "r2": fit.quality.r2, "rmse_mps": fit.quality.rmse, "stretches": fit.stretches,
                        "samples": fit.quality.n_samples}}
    if as_json:
        print_json(doc)
    else:
        print(f"axis z ({fit.stretches} airborne stretches, {fit.quality.n_samples} samples): "
              f"k_thrust {_fmt(fit.k_thrust, ci['k_thrust'])}, t_thrust {_fmt(fit.t_thrust_s, ci['t_thrust_s'])} s, "
              f"2Cv/m {_fmt(fit.drag_per_s, ci['drag_per_s'])} 1/s, dead time {_fmt(fit.delay_s, ci['delay_s'])} s, "
              f"hover-thrust miss u0 {_fmt(fit.u0, ci['u0'])}; R2 {fit.quality.r2:.3f} "
              f"(climb-rate lag t_d {fit.t_d_s:g} s from {base_path.name})")
    if plot is not None:
        _plot_vertical(fit, plot, log)
    if out is not None:
        vertical = dataclasses.replace(base.vertical or VerticalParams(), controller="rmismc", k_thrust=fit.k_thrust,
                                       t_thrust_s=fit.t_thrust_s, c_v=fit.c_v(mass), t_d_s=fit.t_d_s,
                                       t_delay_s=fit.delay_s)
        new = dataclasses.replace(base, name=out.stem, vertical=vertical,
                                  description=f"{base.description}; [vertical] identified by flightctl identify --axis z "
                                              f"from {Path(str(log)).name}")
        try:
            gains_from_dict(gains_to_dict(new), str(out))
        except GainsError as exc:
            raise _Refused(f"fitted model not usable: {exc}") from None
        header = [f"[vertical] identified by `flightctl identify --axis z` from {log}; every other section from "
                  f"{base_path}.", f"{doc['vertical']}"]
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            dump_gains(new, out, header="\n".join(header))
        except OSError as exc:
            raise _Refused(f"{out}: cannot write ({exc.strerror or exc.__class__.__name__})") from None
        if not as_json:
            print(f"gains written to {out}", file=sys.stderr)


def _plot_vertical(fit: Any, plot: Path, log: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    for i, (t, v, sim) in enumerate(fit.windows):
        ax.plot(t, v, color="tab:blue", lw=0.8, label="measured" if i == 0 else None)
        ax.plot(t, sim, color="tab:orange", lw=0.8, label="model" if i == 0 else None)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("climb rate (m/s)")
    ax.set_title(f"flightctl identify --axis z: {Path(str(log)).name} (R2 {fit.quality.r2:.3f})")
    ax.legend()
    try:
        fig.savefig(plot)
    except (OSError, ValueError) as exc:
        raise _Refused(f"{plot}: cannot write the figure ({exc})".splitlines()[0]) from None
    finally:
        plt.close(fig)


def register(app: typer.Typer) -> None:
    """Add ``identify`` to the flightctl CLI."""
    app.command("identify")(identify_command)
