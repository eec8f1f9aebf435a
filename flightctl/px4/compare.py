"""RM-ISMC vs flightctl's PID vs PX4's own velocity controller, on the real PX4 (SIH), nominal and payload.

Every flight is on a fresh PX4 start (same boot, same estimator state, same takeoff), the same
velocity profile, the same metrics (:func:`flightctl.run_metrics.flight_metrics`, on PX4's own
LOCAL_POSITION_NED velocity):

* ``rmismc``: flightctl RM-ISMC over SET_ATTITUDE_TARGET (the gains file),
* ``pid``: flightctl's velocity PID (the gains file's ``[pid]``), same runtime, same output path,
* ``px4``: PX4's own mc_pos_control velocity loop with its defaults
  (SET_POSITION_TARGET_LOCAL_NED with velocity only).

Payload: the same flights with ``SIH_MASS`` raised (1.815 kg = +81.5 %), the gains unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightctl.exits import ExitCode
from flightctl.px4 import missions
from flightctl.px4.compare_metrics import summarize
from flightctl.px4.sitl import Px4Sitl
from flightctl.jsonio import dumps

CONTROLLERS = ("rmismc", "pid", "px4")
LABELS = {"rmismc": "RM-ISMC (flightctl)", "pid": "PID (flightctl)", "px4": "PX4 velocity (mc_pos_control)"}
NOMINAL_MASS_KG = 1.0  # SIH_MASS default
PAYLOAD_MASS_KG = 1.815  # +81.5 %, the paper's payload ratio


@dataclass
class CompareSpec:
    out_dir: Path
    gains: Path
    mission: dict
    masses_kg: tuple[float, ...] = (NOMINAL_MASS_KG, PAYLOAD_MASS_KG)
    controllers: tuple[str, ...] = CONTROLLERS
    instance: int = 4
    speed_factor: float = 5.0
    takeoff_alt_m: float = 5.0
    px4_params: dict = field(default_factory=dict)  # PX4 parameters every flight boots with (beside SIH_MASS)


def mass_key(mass_kg: float) -> str:
    return f"m{mass_kg:g}kg"


NOT_FLOWN_RETRIES = 1  # fresh PX4s after one that never let the flight start


def fly_one(spec: CompareSpec, controller: str, mass_kg: float, console=None, progress=None) -> dict:
    """One flight on a fresh PX4; returns the run summary (also ``run.json`` in its folder).

    Both flightctl controllers fly with the runtime's tilt limit at the gains file's ``u_max_rad``;
    PX4's own loop with its MPC_TILTMAX_AIR 45 deg. A PX4 that never lets the flight start (exit
    NOT_FLOWN: on a starved machine SIH's baro and compass can time out during take-off and PX4
    lands blind) is not a result of the controller: the flight is flown again on a fresh PX4 (at
    most :data:`NOT_FLOWN_RETRIES` times); the first attempt's folder is kept beside it
    (``<controller>-not-flown-1``) and named in the summary's ``not_flown``.
    """
    out = spec.out_dir / mass_key(mass_kg) / controller
    earlier: list[dict] = []
    for attempt in range(1, NOT_FLOWN_RETRIES + 2):
        summary = _fly_on_fresh_px4(spec, controller, mass_kg, out, console)
        if summary["exit_code"] != ExitCode.NOT_FLOWN or attempt > NOT_FLOWN_RETRIES:
            break
        kept = out.with_name(f"{controller}-not-flown-{attempt}")
        out.rename(kept)
        earlier.append({"folder": str(kept), "exit_reason": summary["exit_reason"]})
        if progress:
            progress(f"PX4 did not let {LABELS[controller]} fly ({summary['exit_reason']}): once more on a fresh PX4")
    summary["not_flown"] = earlier
    (out / "run.json").write_text(dumps(summary), encoding="utf-8")
    return summary


def _fly_on_fresh_px4(spec: CompareSpec, controller: str, mass_kg: float, out: Path, console=None) -> dict:
    from flightctl.gains import load_gains
    from flightctl.runs import RunSpec, fly_run

    params = dict(spec.px4_params) | ({} if abs(mass_kg - NOMINAL_MASS_KG) < 1e-9 else {"SIH_MASS": mass_kg})
    with Px4Sitl(instance=spec.instance, speed_factor=spec.speed_factor, params=params,
                 run_dir=out / "px4") as px4:
        run = RunSpec(missions.mission(spec.mission), spec.gains, out, controller="pid" if controller == "pid" else "rmismc",
                      connect=px4.offboard_url, sitl=None, clock="vehicle", takeoff_alt_m=spec.takeoff_alt_m,
                      velocity_command=controller == "px4", label=f"{controller}@{mass_kg:g}kg",
                      max_tilt_rad=load_gains(spec.gains).ismc.u_max_rad)
        summary = fly_run(run, console=console)
        summary["px4_params"] = params
        summary["ulogs"] = [str(p) for p in px4.ulogs()]
    return summary


FIGURES = (("t90_s", "t90 (s)", "time to 90 % of a 5 m/s step"), ("overshoot_mps", "overshoot (m/s)", "largest overshoot"),
           ("steady_rms_mps", "steady RMS (m/s)", "steady RMS error, last 2 s of each step and hover"),
           ("sine_rms_mps", "sine RMS (m/s)", "RMS error on the 2 m/s sine"),
           ("peak_tilt_deg", "peak tilt (deg)", "peak tilt"), ("altitude_max_dev_m", "alt. dev (m)", "largest altitude deviation"),
           ("hover_osc_rad", "hover osc. (rad)", "attitude oscillation in hover (amplitude)"),
           ("hover_osc_band_rad", "hover 1.5-3 Hz (rad)", "hover oscillation at the dead-time frequency"),
           ("true_steady_rms_mps", "true steady RMS (m/s)", "steady RMS on SIH's truth"),
           ("ekf_steady_floor_mps", "EKF floor (m/s)", "steady RMS on target exactly (estimate - truth)"),
           ("ekf_error_rms_mps", "EKF error (m/s)", "PX4's velocity estimate - SIH's truth"))
# what the estimator shows, not how a controller flies: left out of the "where RM-ISMC is not better" list
ESTIMATOR_FIGURES = ("ekf_steady_floor_mps", "ekf_error_rms_mps")


def run_comparison(spec: CompareSpec, console=None, progress=None) -> dict:
    spec.out_dir.mkdir(parents=True, exist_ok=True)
    missions.write(spec.mission, spec.out_dir / "mission.toml")
    results: dict = {"gains": str(spec.gains), "mission": spec.mission["name"], "speed_factor": spec.speed_factor,
                     "px4_params": dict(spec.px4_params), "masses_kg": list(spec.masses_kg), "runs": {}}
    for mass in spec.masses_kg:
        for ctl in spec.controllers:
            if progress:
                progress(f"flying {LABELS[ctl]} at {mass:g} kg on a fresh PX4")
            summary = fly_one(spec, ctl, mass, console=console, progress=progress)
            record = spec.out_dir / mass_key(mass) / ctl / "flight.csv"
            results["runs"].setdefault(mass_key(mass), {})[ctl] = summarize(summary, record)
    if len(spec.masses_kg) > 1:
        base, heavy = mass_key(spec.masses_kg[0]), mass_key(spec.masses_kg[-1])
        results["payload_change"] = {
            ctl: {k: results["runs"][heavy][ctl][k] - results["runs"][base][ctl][k] for k, _, _ in FIGURES}
            | {"rms_error_mps": results["runs"][heavy][ctl]["rms_error_mps"] - results["runs"][base][ctl]["rms_error_mps"]}
            for ctl in spec.controllers}
    results["verdict"] = verdict(results, spec)
    (spec.out_dir / "compare.json").write_text(dumps(results), encoding="utf-8")
    plot_all(results, spec)
    (spec.out_dir / "report.md").write_text(markdown(results, spec), encoding="utf-8")
    return results


WITHIN = 0.10  # "best or within 10 % of the best" (the targets)
MAX_OVERSHOOT_FRACTION = 0.10  # of the step


def _standing(me: float, others: dict[str, float]) -> tuple[bool, str]:
    """(holds, text): is ``me`` the lowest, or within :data:`WITHIN` of the lowest finite other?"""
    finite = {c: v for c, v in others.items() if math.isfinite(v)}
    if not math.isfinite(me):
        return False, "not reached"
    if not finite:
        return True, "best (no other reached it)"
    best_c = min(finite, key=finite.get)
    best = finite[best_c]
    if me <= best:
        return True, f"best ({LABELS[best_c]} {best:.3f})"
    ratio = me / best - 1.0 if best > 0 else math.inf
    return ratio <= WITHIN, f"{100 * ratio:.0f} % above the best ({LABELS[best_c]} {best:.3f})"


def verdict(results: dict, spec: CompareSpec) -> list[str]:
    """Plain statements of where RM-ISMC stands on the issue's targets: at each mass best or within
    10 % of the best of the others on step t90 (its overshoot at most 10 % of the 5 m/s step),
    steady RMS and sine RMS; under payload the smallest change; then everything it is not best at."""
    out = []
    ctls = [c for c in spec.controllers if c != "rmismc"]
    if "rmismc" not in spec.controllers or not ctls:
        return out
    for mass in spec.masses_kg:
        runs_m = results["runs"][mass_key(mass)]
        me = runs_m["rmismc"]
        for key, label in (("t90_s", "t90"), ("steady_rms_mps", "steady RMS"), ("sine_rms_mps", "sine RMS")):
            holds, text = _standing(me[key], {c: runs_m[c][key] for c in ctls})
            extra = ""
            if key == "t90_s":
                os_ok = me["overshoot_mps"] <= MAX_OVERSHOOT_FRACTION * 5.0
                holds = holds and os_ok
                extra = f", overshoot {me['overshoot_mps']:.3f} m/s ({'within' if os_ok else 'beyond'} 10 % of 5 m/s)"
            out.append(f"{mass:g} kg, {label}: RM-ISMC {me[key]:.3f}: {text}{extra}: {'holds' if holds else 'DOES NOT hold'}")
    if "payload_change" in results:
        ch = results["payload_change"]
        for key, label in (("steady_rms_mps", "steady RMS"), ("sine_rms_mps", "sine RMS"), ("t90_s", "t90")):
            mine = abs(ch["rmismc"][key])
            others = {c: abs(ch[c][key]) for c in ctls}
            holds, text = _standing(mine, others)
            out.append(f"|change| under payload, {label}: RM-ISMC {mine:.3f}: {text}: {'holds' if holds else 'DOES NOT hold'}")
    for mass in spec.masses_kg:
        runs_m = results["runs"][mass_key(mass)]
        for key, label, _ in FIGURES + (("rms_error_mps", "RMS error over the whole mission (m/s)", ""),):
            if key in ESTIMATOR_FIGURES:
                continue
            worse = [c for c in ctls if runs_m["rmismc"][key] > runs_m[c][key]]
            if worse:
                out.append(f"where RM-ISMC is not better, {mass:g} kg: {label} {runs_m['rmismc'][key]:.3f} vs "
                           + ", ".join(f"{LABELS[c]} {runs_m[c][key]:.3f}" for c in worse))
    for mass in spec.masses_kg:
        for c in spec.controllers:
            sk = results["runs"][mass_key(mass)][c]["skipped_periods"]
            if sk > 0.05:
                out.append(f"caution: {LABELS[c]} at {mass:g} kg skipped {100 * sk:.0f} % of its 50 Hz periods "
                           "(machine too loaded for the speed factor: fly again, or lower --speed)")
    return out


# ---------------------------------------------------------------------------------- output
def table_rows(results: dict, spec: CompareSpec):
    """(mass label, controller label, formatted figures...) for the table and the markdown."""
    rows = []
    for mass in spec.masses_kg:
        for ctl in spec.controllers:
            r = results["runs"][mass_key(mass)][ctl]
            rows.append((f"{mass:g} kg", LABELS[ctl], *(f"{r[k]:.3f}" if k != "peak_tilt_deg" else f"{r[k]:.1f}"
                                                       for k, _, _ in FIGURES), f"{r['rms_error_mps']:.3f}"))
    return rows


def change_rows(results: dict, spec: CompareSpec):
    rows = []
    for ctl in spec.controllers:
        c = results["payload_change"][ctl]
        rows.append((LABELS[ctl], *(f"{c[k]:+.3f}" if k != "peak_tilt_deg" else f"{c[k]:+.1f}" for k, _, _ in FIGURES),
                     f"{c['rms_error_mps']:+.3f}"))
    return rows


HEADERS = [label for _, label, _ in FIGURES] + ["RMS all (m/s)"]


def rich_tables(results: dict, spec: CompareSpec):
    from rich.table import Table

    t = Table(title=f"PX4 SIH: {results['mission']} (gains {Path(spec.gains).name})")
    for h in ["mass", "controller", *HEADERS]:
        t.add_column(h, justify="right" if h not in ("controller",) else "left")
    for row in table_rows(results, spec):
        t.add_row(*row)
    out = [t]
    if "payload_change" in results:
        c = Table(title=f"change with payload ({spec.masses_kg[0]:g} -> {spec.masses_kg[-1]:g} kg, "
                        f"+{100 * (spec.masses_kg[-1] / spec.masses_kg[0] - 1):.1f} %)")
        for h in ["controller", *HEADERS]:
            c.add_column(h, justify="right" if h != "controller" else "left")
        for row in change_rows(results, spec):
            c.add_row(*row)
        out.append(c)
    return out


def _md_table(headers, rows) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def markdown(results: dict, spec: CompareSpec) -> str:
    md = ["# RM-ISMC vs PID vs PX4's velocity controller on the real PX4 (SIH hexacopter)", "",
          f"Mission `{results['mission']}` (file `mission.toml`), gains `{spec.gains}`, each flight on a fresh PX4 "
          f"(SITL, SIH, lockstep at PX4_SIM_SPEED_FACTOR {spec.speed_factor:g}), take-off to {spec.takeoff_alt_m:g} m "
          "by PX4, then OFFBOARD. "
          + (f"Every flight boots with {', '.join(f'{k}={v:g}' for k, v in spec.px4_params.items())} (`--px4-param`). "
             if spec.px4_params else "")
          + "PX4's velocity controller flies with its default parameters. Velocity is PX4's own "
          "estimate (LOCAL_POSITION_NED). t90 is the mean over the 5 m/s steps; overshoot the largest over steps and "
          "returns to hover (inf: some step never reached 90 % within its 8 s); steady RMS the mean over the last 2 s "
          "of every constant piece (steps and hovers); sine RMS over the sine's ticks (2-D). Errors are against the raw "
          "target, so RM-ISMC's reference model (its shaping lag) counts against it on the sine. Hover oscillation: "
          "the amplitude (sqrt 2 x RMS above 0.3 Hz: lean, drift and slow wander removed) of roll or pitch, "
          "whichever is larger, over every hover piece from 2 s after it starts; hover 1.5-3 Hz: the same in the band "
          "where PX4's attitude dead time makes a design without it oscillate (2-2.3 Hz). True steady RMS: the same "
          "pieces on the velocity SIH simulates (the ULog's vehicle_local_position_groundtruth), not the estimate the "
          "controllers fly on; EKF floor: the steady RMS a vehicle exactly on its target would show on the estimate (the "
          "estimate minus the truth over the same windows): a steady RMS below it is the vehicle moving with the "
          "estimator's error; EKF error: the RMS of that estimate minus the truth over the mission (nan: no ground "
          "truth in the log).", "",
          "## Results", "", _md_table(["mass", "controller", *HEADERS], table_rows(results, spec)), ""]
    if "payload_change" in results:
        md += [f"## Change with payload (SIH_MASS {spec.masses_kg[0]:g} -> {spec.masses_kg[-1]:g} kg)", "",
               _md_table(["controller", *HEADERS], change_rows(results, spec)), ""]
    md += ["## Verdict (the issue's targets)", ""] + [f"- {v}" for v in results.get("verdict", [])] + [""]
    md += ["## Per step", ""]
    for mass in spec.masses_kg:
        for ctl in spec.controllers:
            r = results["runs"][mass_key(mass)][ctl]
            again = "".join(f"; flown again after PX4 did not let it start: {a['exit_reason']}" for a in r.get("not_flown", []))
            md.append(f"**{LABELS[ctl]}, {mass:g} kg** (exit: {r['exit_reason']}; skipped control periods "
                      f"{100 * r['skipped_periods']:.1f} %{again})")
            md.append("")
            md.append(_md_table(["target N,E (m/s)", "step (m/s)", "t90 (s)", "overshoot (m/s)", "steady RMS (m/s)"],
                                [(f"{s['target_ned_mps'][0]:.2f}, {s['target_ned_mps'][1]:.2f}", f"{s['step_mps']:.2f}",
                                  f"{s['t90_s']:.2f}", f"{s['overshoot_mps']:.3f}", f"{s['steady_rms_mps']:.3f}")
                                 for s in r["steps"]]))
            md.append("")
    md += ["## Figures", ""]
    for mass in spec.masses_kg:
        md.append(f"![velocity at {mass:g} kg](velocity_{mass_key(mass)}.png)")
    md.append("![figures](figures.png)")
    md.append("")
    return "\n".join(md)


def plot_all(results: dict, spec: CompareSpec) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flightctl.run_metrics import load_mission_rows

    colors = {"rmismc": "tab:blue", "pid": "tab:orange", "px4": "tab:green"}
    for mass in spec.masses_kg:
        fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True)
        target_drawn = False
        for ctl in spec.controllers:
            d = load_mission_rows(spec.out_dir / mass_key(mass) / ctl / "flight.csv")
            if not target_drawn:
                axes[0].plot(d["t_s"], d["target_vn_mps"], "k--", lw=1, label="target")
                axes[1].plot(d["t_s"], d["target_ve_mps"], "k--", lw=1, label="target")
                target_drawn = True
            axes[0].plot(d["t_s"], d["vn_mps"], color=colors[ctl], lw=1.2, label=LABELS[ctl])
            axes[1].plot(d["t_s"], d["ve_mps"], color=colors[ctl], lw=1.2, label=LABELS[ctl])
            axes[2].plot(d["t_s"], np.degrees(np.hypot(d["roll_rad"], d["pitch_rad"])), color=colors[ctl], lw=1,
                         label=LABELS[ctl])
        axes[0].set_ylabel("north velocity (m/s)")
        axes[1].set_ylabel("east velocity (m/s)")
        axes[2].set_ylabel("tilt (deg)")
        axes[2].set_xlabel("mission time (s, PX4 clock)")
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"PX4 SIH hexacopter, {mass:g} kg: velocity tracking")
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(spec.out_dir / f"velocity_{mass_key(mass)}.png", dpi=110)
        plt.close(fig)
    fig, axes = plt.subplots(2, math.ceil(len(FIGURES) / 2), figsize=(21, 6.5))
    width = 0.8 / max(1, len(spec.masses_kg))
    x = np.arange(len(spec.controllers))
    for ax in axes.ravel()[len(FIGURES):]:
        ax.axis("off")
    for ax, (key, label, title) in zip(axes.ravel(), FIGURES):
        for i, mass in enumerate(spec.masses_kg):
            vals = [results["runs"][mass_key(mass)][c][key] for c in spec.controllers]
            ax.bar(x + (i - (len(spec.masses_kg) - 1) / 2) * width, vals, width, label=f"{mass:g} kg")
        ax.set_xticks(x, [c if c != "rmismc" else "RM-ISMC" for c in spec.controllers])
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("PX4 SIH: RM-ISMC vs PID vs PX4 velocity control, nominal and +81.5 % payload")
    fig.tight_layout()
    fig.savefig(spec.out_dir / "figures.png", dpi=110)
    plt.close(fig)
