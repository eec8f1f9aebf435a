"""A bad day, measured: every fault scenario (faults/*.toml) flown on the SITL in lockstep, with
each controller, and what the vehicle did (``flightctl faults run``).

Per flight: how it ended (the exit status), the largest velocity error (over the mission and
while a fault was active), the largest altitude loss, whether it ended safe (airborne in a hold,
or landed; never a crash or a flyaway: the vehicle is watched on its own for a while after
flightctl let go) and whether the record is complete.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from flightctl.builtin_missions import builtin_path
from flightctl.mission import load_mission
from flightctl.runs import RunSpec, SitlSpec

DEFAULT_MISSION = "cruise"
OBSERVE_S = 8.0  # vehicle seconds watched after the hand-back


class FaultScenarioError(ValueError):
    """A scenario file that cannot be flown (one line)."""


def builtin_faults_dir() -> Path:
    import flightctl.builtin_faults as pkg

    return Path(pkg.__file__).resolve().parent


def scenario_paths(items: list[str], all_: bool) -> list[Path]:
    """Files or names of shipped scenarios (``rtk-dropout-2s``), or every shipped one."""
    shipped = builtin_faults_dir()
    if all_:
        return sorted(shipped.glob("*.toml"))
    out = []
    for item in items:
        path = Path(item)
        if not path.exists():
            path = shipped / (item if item.endswith(".toml") else f"{item}.toml")
        if not path.exists():
            names = ", ".join(p.stem for p in sorted(shipped.glob("*.toml")))
            raise FaultScenarioError(f"no fault scenario {item!r}: give a file or one of {names}")
        out.append(path)
    return out


def load(path: Path):
    """The SITL's own validation of the file, and its [flight] table."""
    import tomllib

    from sitl.faults.scenario import FaultFileError, load_scenario

    try:
        scenario = load_scenario(path)
    except FaultFileError as exc:
        raise FaultScenarioError(str(exc)) from None
    flight = tomllib.loads(path.read_text(encoding="utf-8")).get("flight", {})
    return scenario, flight


def fault_specs(paths: list[Path], controllers: tuple[str, ...], gains: Path, out_dir: Path, seed: int = 0,
                baselines: bool = True) -> list[RunSpec]:
    """Every scenario with every controller; with ``baselines``, also each (mission, payload) once
    without faults per controller, to say how much a fault made the error grow."""
    specs, plain = [], {}
    for path in paths:
        scenario, flight = load(path)
        name = flight.get("mission", DEFAULT_MISSION)
        mission_file = builtin_path(name) or Path(name)
        if not mission_file.exists():
            raise FaultScenarioError(f"{path.name}: flight.mission: no mission {name!r}")
        mission = load_mission(mission_file)
        sitl = SitlSpec(payload_kg=float(flight.get("payload_kg", 0.0)), faults=str(path), seed=seed)
        for ctl in controllers:
            specs.append(RunSpec(mission, gains, out_dir / f"{scenario.name}_{ctl}", controller=ctl, sitl=sitl,
                                 label=f"{scenario.name} {ctl}", observe_s=OBSERVE_S))
            plain.setdefault((mission.name, sitl.payload_kg, ctl), mission)
    if baselines:
        for (name, kg, ctl), mission in plain.items():
            specs.append(RunSpec(mission, gains, out_dir / f"{BASELINE}-{name}-{kg:g}kg_{ctl}", controller=ctl,
                                 sitl=SitlSpec(payload_kg=kg, seed=seed), label=f"{BASELINE}-{name}-{kg:g}kg {ctl}",
                                 observe_s=OBSERVE_S))
    return specs


BASELINE = "no-fault"


def with_growth(outcomes: list[dict]) -> list[dict]:
    """Each faulted flight's mean tracking error against the same flight without faults (%)."""
    base = {(o["mission"], o["payload_kg"], o["controller"]): o for o in outcomes if o["scenario"].startswith(BASELINE)}
    for o in outcomes:
        b = base.get((o["mission"], o["payload_kg"], o["controller"]))
        o["baseline_abs_error_mean_mps"] = b["abs_error_mean_mps"] if b else None
        o["error_growth_pct"] = (100.0 * (o["abs_error_mean_mps"] - b["abs_error_mean_mps"]) / b["abs_error_mean_mps"]
                                 if b and b["abs_error_mean_mps"] else None)
    return outcomes


def _rows(record: Path) -> tuple[list[dict], bool]:
    """The record's rows (floats where numeric) and whether it is complete: whole rows, in strictly
    increasing time (the monotonic clock; the vehicle's clock stands still while it is silent, so
    ``t_s`` only never goes back), ending in the final state."""
    rows, whole = [], True
    with open(record, newline="") as f:
        reader = csv.DictReader(f)
        for r in reader:
            if None in r or any(v is None for v in r.values()):
                whole = False
                continue
            rows.append({k: _num(v) for k, v in r.items()})
    t, wall = [r["t_s"] for r in rows], [r["wall_s"] for r in rows]
    ordered = all(b > a for a, b in zip(wall, wall[1:])) and all(b >= a for a, b in zip(t, t[1:]))
    complete = whole and bool(rows) and rows[-1]["state"] == "done" and ordered
    return rows, complete


def _num(v: str):
    try:
        return float(v)
    except ValueError:
        return v


def outcome(result: dict, spec: RunSpec) -> dict:
    """What one faulted flight came to (the fault report's row)."""
    rows, complete = _rows(spec.out_dir / "flight.csv")
    mission = [r for r in rows if r["state"] == "mission" and r["mode"] == "OFFBOARD" and isinstance(r["vn_mps"], float)]
    windows = [(e["t_s"], None) for e in result.get("faults", []) if e["event"] == "start"]
    ends = [e["t_s"] for e in result.get("faults", []) if e["event"] == "end"]
    windows = [(start, min((t for t in ends if t >= start), default=math.inf)) for start, _ in windows]
    err = np.array([math.hypot(r["target_vn_mps"] - r["vn_mps"], r["target_ve_mps"] - r["ve_mps"]) for r in mission])
    vt = np.array([r["vehicle_time_s"] for r in mission])
    steady = _settled(mission, vt)
    during = np.zeros(len(mission), dtype=bool)
    for a, b in windows:
        during |= (vt >= a) & (vt <= b + 2.0)  # the fault and the 2 s after it
    during &= steady
    # altitude lost: in the mission, and after a hand-back to a hold (not a landing asked for)
    alt = np.array([-r["z_m"] for r in mission])
    start_alt = float(alt[0]) if alt.size else math.nan
    after = result.get("after", {})
    lows = [float(np.min(alt))] if alt.size else []
    if after.get("mode") != "AUTO.LAND" and not after.get("landed") and after.get("min_alt_m") is not None:
        lows.append(after["min_alt_m"])
    lowest = min(lows, default=math.nan)
    return {
        "scenario": spec.label.rsplit(" ", 1)[0], "controller": spec.controller, "exit_code": result["exit_code"],
        "mission": spec.mission.name, "payload_kg": spec.sitl.payload_kg,
        "abs_error_mean_mps": result["metrics"].get("abs_error_mean_mps", math.nan),
        "exit_status": result["exit_status"], "exit_reason": result["exit_reason"],
        "faults": result.get("faults", []),
        "max_velocity_error_mps": float(np.max(err[steady])) if steady.any() else math.nan,
        "max_velocity_error_in_fault_mps": float(np.max(err[during])) if during.any() else math.nan,
        "max_altitude_loss_m": float(start_alt - lowest) if math.isfinite(lowest) else math.nan,
        "after": after, "safe": bool(after.get("safe")), "record_complete": complete,
        "mission_s": float(vt[-1] - vt[0]) if vt.size > 1 else 0.0, "out": str(spec.out_dir),
    }


SETTLE_S = 5.0  # after a step of the target, the reference model's ~4.5 s; |r - v| then is the transient


def _settled(mission: list[dict], vt: np.ndarray) -> np.ndarray:
    """Ticks at least SETTLE_S after the target last changed (steady flight)."""
    out = np.zeros(len(mission), dtype=bool)
    changed_at = vt[0] if len(vt) else 0.0
    prev = None
    for i, r in enumerate(mission):
        target = (r["target_vn_mps"], r["target_ve_mps"])
        if prev is not None and max(abs(target[0] - prev[0]), abs(target[1] - prev[1])) > 0.5:
            changed_at = vt[i]
        prev = target
        out[i] = vt[i] - changed_at >= SETTLE_S
    return out


def write_report(outcomes: list[dict], out_dir: Path) -> Path:
    """``faults.md``, ``faults.html`` and ``faults.png`` (each flight's velocity error with its fault windows)."""
    lines = ["# Faults: a bad day, measured", "",
             "Each scenario (faults/*.toml) flown on the SITL in lockstep; `safe`: after flightctl let go the vehicle "
             f"was watched for {OBSERVE_S:g} s of its time: airborne in a hold/land mode and upright, or landed.", "",
             f"Velocity errors are |target - velocity| in steady flight ({SETTLE_S:g} s after a target step); altitude "
             "loss in the mission and, after a hand-back to a hold, while the vehicle held on its own.", "",
             "The mean error (|r - v|) is over the whole mission; 'growth' compares it with the same mission flown "
             f"without faults ({BASELINE} rows).", "",
             "| scenario | controller | exit | how it ended | mean error (m/s) | growth | max error (m/s) "
             "| in the fault (m/s) | max altitude loss (m) | ended | safe | record complete |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for o in outcomes:
        after = o["after"]
        ended = ("landed" if after.get("landed") else f"{after.get('mode', '?')}, {'armed' if after.get('armed') else 'disarmed'}")
        growth = "-" if o.get("error_growth_pct") is None else f"{o['error_growth_pct']:+.0f} %"
        lines.append(f"| {o['scenario']} | {o['controller']} | {o['exit_code']} | {o['exit_reason']} | "
                     f"{_fmt(o['abs_error_mean_mps'])} | {growth} | "
                     f"{_fmt(o['max_velocity_error_mps'])} | {_fmt(o['max_velocity_error_in_fault_mps'])} | "
                     f"{_fmt(o['max_altitude_loss_m'])} | {ended} | {'yes' if o['safe'] else 'NO'} | "
                     f"{'yes' if o['record_complete'] else 'NO'} |")
    _plot(outcomes, out_dir / "faults.png")
    lines += ["", "![velocity error with the fault windows](faults.png)", ""]
    md = out_dir / "faults.md"
    md.write_text("\n".join(lines), encoding="utf-8")
    from flightctl.report import markdown_to_html

    (out_dir / "faults.html").write_text(markdown_to_html("\n".join(lines), "flightctl faults"), encoding="utf-8")
    return md


def _fmt(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{x:.2f}"


def _plot(outcomes: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = sorted({o["scenario"] for o in outcomes})
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(9, 1.8 * len(scenarios) + 0.5), squeeze=False, sharex=True)
    for ax, name in zip(axes[:, 0], scenarios):
        for o in (o for o in outcomes if o["scenario"] == name):
            rows, _ = _rows(Path(o["out"]) / "flight.csv")
            m = [r for r in rows if r["state"] == "mission" and isinstance(r["vn_mps"], float)]
            if not m:
                continue
            t0 = m[0]["vehicle_time_s"]
            ax.plot([r["vehicle_time_s"] - t0 for r in m],
                    [math.hypot(r["target_vn_mps"] - r["vn_mps"], r["target_ve_mps"] - r["ve_mps"]) for r in m],
                    lw=0.8, label=o["controller"])
            for e in (e for e in o["faults"] if e["event"] == "start"):
                end = next((x["t_s"] for x in o["faults"] if x["event"] == "end" and x["index"] == e["index"]), None)
                ax.axvspan(e["t_s"] - t0, (end if end is not None else m[-1]["vehicle_time_s"]) - t0, color="r", alpha=0.08)
        ax.set_ylabel("|r - v|")
        ax.set_title(name, fontsize=9, loc="left")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("mission time (s); shaded: fault active")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
