"""What a tune leaves in its folder: ``gains.toml``, ``report.md``/``.html``, ``tune.json``, figures.

``gains.toml``'s header says what was tuned, when, how well the model fits and how the
verification came out; gains that were not verified say so in their first line (and a tune
that was refused writes none at all, only ``first_gains.toml`` when a first design was flown).
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

from flightctl.gains import dump_gains
from flightctl.jsonio import dumps
from flightctl.tune.fit import axis_summary
from flightctl.tune.session import TuneOptions, TuneResult, flight_time_s


def _f(x, spec: str = ".3g") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def verified(res: TuneResult) -> bool:
    return res.verification is not None and res.verification.ok and res.exit_code == 0


def gains_header(opt: TuneOptions, res: TuneResult) -> str:
    ver = res.verification
    state = "VERIFIED" if verified(res) else "UNVERIFIED"
    why = "" if verified(res) else f": {res.reason or 'no verification flight'}"
    lines = [f"{state} by flightctl tune{why}",
             f"Vehicle: {opt.vehicle or opt.url}, {opt.mass_kg:g} kg; tuned {_dt.datetime.now().astimezone():%Y-%m-%d %H:%M %Z}"
             f" from {opt.base_source}.",
             "Model: K_att, T_att and t_delay_s from the dead-time fit of the attitude loop (autopilot's velocity loop "
             "doublets, then flightctl's attitude doublets), drag and velocity lag from the velocity fit."]
    if res.fit is not None:
        for p in res.fit.phases:
            for a in (axis_summary(r) for r in p.axes):
                lines.append(f"{p.phase} axis {a['axis']}: K_att {a['k_att']:.4f} +/- {a['k_att_ci95']:.2g}, T_att "
                             f"{a['t_att_s']:.4f} +/- {a['t_att_ci95_s']:.2g} s, dead time {a['t_delay_s']:.3f} +/- "
                             f"{a['t_delay_ci95_s']:.2g} s (R2 {a['attitude_r2']:.3f}); 2Cv/m "
                             f"{_f(a.get('drag_per_s'), '.4f')} +/- {_f(a.get('drag_ci95_per_s'), '.2g')} 1/s, t_d "
                             f"{_f(a.get('t_d_s'), '.3f')} s (R2 {_f(a.get('velocity_r2'), '.3f')})")
        if res.fit.hover is not None:
            lines.append(f"Hover check: {res.fit.hover.speed_rms_mps:.3f} m/s RMS, drift {res.fit.hover.drift_m:.2f} m; "
                         f"hover thrust {_f(res.fit.hover_thrust, '.3f')} (the runtime learns it at every engagement)")
        if res.fit.link_delay_s is not None:
            lines.append(f"Dead time {res.fit.model['t_delay_s']:.3f} s: the excitation's plus {res.fit.link_delay_s:.3f} s "
                         "by which flightctl's own doublets lag it (the link)")
    if res.tuned is not None:
        lines += [f"design: {n}" for n in res.tuned.notes]
    if ver is not None:
        lines.append(f"Verification: flown vs predicted {ver.rms_diff_mps:.3f} m/s RMS ({ver.rel_rms_diff:.0%} of "
                     f"{ver.peak_target_mps:g} m/s), t90 {_f(ver.t90_flown_s, '.2f')} s flown / "
                     f"{_f(ver.t90_predicted_s, '.2f')} s predicted, sine RMS {_f(ver.sine_rms_flown_mps, '.3f')} / "
                     f"{_f(ver.sine_rms_predicted_mps, '.3f')} m/s, steady RMS {_f(ver.steady_rms_flown_mps, '.3f')} m/s")
    return "\n".join(lines)


def document(opt: TuneOptions, res: TuneResult) -> dict:
    """``tune.json`` and ``--json``'s document."""
    return {
        "exit_code": res.exit_code,
        "reason": res.reason,
        "verified": verified(res),
        "gains": str(res.gains_path) if res.gains_path else None,
        "out": str(opt.out_dir),
        "base": opt.base_source,
        "mass_kg": opt.mass_kg,
        "flight_time_s": flight_time_s(res),
        "phases": [{"phase": p.phase, "record": str(p.record_dir / "flight.csv"), "exit_code": p.summary.get("exit_code"),
                    "exit_reason": p.summary.get("exit_reason"), "mission": p.mission.name,
                    "mission_s": p.mission.duration_s, "airborne_span_s": p.summary.get("airborne_span_s"),
                    "peak_tilt_rad": p.summary.get("peak_tilt_rad")}
                   for p in res.phases],
        "fit": res.fit.summary() if res.fit is not None else None,
        "design": None if res.tuned is None else {
            "c": res.tuned.gains.ismc.c, "c_base": res.tuned.c_before, "notes": list(res.tuned.notes),
            "reference_t90_s": res.tuned.design.tuning.t90_s if res.tuned.design.tuning else None,
            "reference_scale": res.tuned.design.tuning.scale if res.tuned.design.tuning else None,
            "authority_rad": res.tuned.design.authority.authority_rad},
        "verification": res.verification.summary() if res.verification is not None else None,
    }


def _plot(res: TuneResult, path: Path) -> bool:
    verify = [p for p in res.phases if p.phase == "verify"]
    if res.prediction is None or res.verification is None or not verify:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flightctl.run_metrics import load_mission_rows

    flown = load_mission_rows(verify[0].record_dir / "flight.csv")
    p = res.prediction
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, k, name in ((axes[0], "vn", "north (step)"), (axes[1], "ve", "east (sine)")):
        ax.plot(p["t_s"], p[f"target_{k}_mps"], "k:", lw=1, label="target")
        ax.plot(p["t_s"], p[f"{k}_mps"], "C1", lw=1.5, label="predicted (identified model)")
        ax.plot(flown["t_s"], flown[f"{k}_mps"], "C0", lw=1, label="flown")
        ax.set_ylabel(f"v {name} (m/s)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time in the verification (s)")
    fig.suptitle("flightctl tune: the verification against its prediction")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_outputs(opt: TuneOptions, res: TuneResult, figures: bool = True) -> dict:
    """Write the folder as it stands (after every step, each file replaced whole; ``figures``:
    draw the figures too, a few seconds of matplotlib: at the end only)."""
    out = opt.out_dir
    if res.first is not None:
        dump_gains(res.first.gains, out / "first_gains.toml",
                   header="UNVERIFIED: the first design of flightctl tune (excitation by the autopilot alone), flown "
                          "for the attitude doublets only\n" + gains_header(opt, res).split("\n", 1)[1])
    if res.tuned is not None:
        res.gains_path = out / "gains.toml"
        dump_gains(res.tuned.gains, res.gains_path, header=gains_header(opt, res))
    figure = figures and _plot(res, out / "verification.png")
    fits = []
    if figures and res.fit is not None:
        from flightctl.ident.plot import plot_identification

        for p in res.fit.phases:
            name = f"fit_{p.phase}.png"
            try:
                plot_identification(list(p.axes), out / name, 1.0 / opt.base.loop_rate_hz,
                                    opt.base.model.gravity_mps2, title=f"flightctl tune: {p.phase}")
                fits.append(name)
            except (OSError, ValueError):
                pass
    doc = document(opt, res)
    (out / "tune.json").write_text(dumps(doc), encoding="utf-8")
    md = markdown(opt, res, doc, figure, fits)
    (out / "report.md").write_text(md, encoding="utf-8")
    from flightctl.report import markdown_to_html

    (out / "report.html").write_text(markdown_to_html(md, "flightctl tune"), encoding="utf-8")
    return doc


def markdown(opt: TuneOptions, res: TuneResult, doc: dict, figure: bool, fits: list[str]) -> str:
    lines = ["# flightctl tune", "",
             f"Vehicle: {opt.vehicle or opt.url}, {opt.mass_kg:g} kg; base gains {opt.base_source}.", "",
             f"**Result: {'verified' if doc['verified'] else 'not verified'}** (exit {res.exit_code}): {res.reason}", "",
             f"Flight time (first airborne tick to last, phases and the holds between them): "
             f"{doc['flight_time_s']:.0f} s", "",
             "| phase | mission | s | peak tilt (rad) | ended |", "|---|---|---|---|---|"]
    for p in doc["phases"]:
        lines.append(f"| {p['phase']} | {p['mission']} | {p['mission_s']:.0f} | {_f(p.get('peak_tilt_rad'), '.2f')} | "
                     f"{p['exit_reason']} |")
    if res.fit is not None:
        lines += ["", "## Fits", "",
                  "| phase | axis | K_att | T_att (s) | dead time (s) | R2 att | 2Cv/m (1/s) | t_d (s) | R2 vel |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for p in res.fit.phases:
            for a in (axis_summary(r) for r in p.axes):
                lines.append(f"| {p.phase} | {a['axis']} | {a['k_att']:.3f} +/- {a['k_att_ci95']:.2g} | "
                             f"{a['t_att_s']:.3f} +/- {a['t_att_ci95_s']:.2g} | {a['t_delay_s']:.3f} +/- "
                             f"{a['t_delay_ci95_s']:.2g} | {a['attitude_r2']:.3f} | {_f(a.get('drag_per_s'), '.3f')} +/- "
                             f"{_f(a.get('drag_ci95_per_s'), '.2g')} | {_f(a.get('t_d_s'), '.3f')} | "
                             f"{_f(a.get('velocity_r2'), '.3f')} |")
        m = res.fit.model
        lines += ["", "Model designed on (inverse-variance mean of the axes that passed the bounds): "
                  + ", ".join(f"{k} {v:.4g}" for k, v in m.items()), ""]
        lines += [f"- warning: {w}" for w in res.fit.warnings]
        lines += [f"![{n}]({n})" for n in fits]
    if res.tuned is not None:
        d = res.tuned.design
        lines += ["", "## Design", "", "| quantity | value |", "|---|---|",
                  f"| c (base) | {res.tuned.gains.ismc.c:g} ({res.tuned.c_before:g}) |",
                  f"| switching authority (rad) | {d.authority.authority_rad:.3f} |",
                  f"| reference scale / t90 (s) | {_f(d.tuning.scale if d.tuning else None)} / "
                  f"{_f(d.tuning.t90_s if d.tuning else None)} |",
                  f"| tilt limit (rad) | {res.tuned.gains.ismc.u_max_rad:g} |",
                  f"| disturbance_q | {res.tuned.gains.kalman.disturbance_q:g} |",
                  f"| dead time in the design (s) | {res.tuned.gains.model.t_delay_s:.3f} |"]
        lines += [f"- {n}" for n in res.tuned.notes]
    if res.verification is not None:
        v = doc["verification"]
        lines += ["", "## Verification: flown against predicted", "", "| figure | flown | predicted | bound |",
                  "|---|---|---|---|",
                  f"| RMS difference (m/s) | {v['rms_diff_mps']:.3f} ({v['rel_rms_diff']:.0%}) | - | "
                  f"{v['bound_rel_rms_diff']:.0%} of the peak target |",
                  f"| step t90 (s) | {_f(v['t90_flown_s'], '.2f')} | {_f(v['t90_predicted_s'], '.2f')} | +/-35 % + 0.3 s |",
                  f"| step steady RMS (m/s) | {_f(v['steady_rms_flown_mps'], '.3f')} | "
                  f"{_f(v['steady_rms_predicted_mps'], '.3f')} | - |",
                  f"| sine RMS error (m/s) | {_f(v['sine_rms_flown_mps'], '.3f')} | {_f(v['sine_rms_predicted_mps'], '.3f')} "
                  f"| 1.6 x predicted + 0.1 |"]
        lines += [f"- {p}" for p in v["problems"]]
        if figure:
            lines += ["", "![verification](verification.png)"]
    return "\n".join(lines) + "\n"
