#!/usr/bin/env python3
"""The operator's panels, once: the Foxglove layout (docs/foxglove-layout.json) and the same panels
drawn with matplotlib from a flight's flight.mcap (docs/foxglove-panels.png).

The Foxglove desktop app cannot run on the machine this project is built on, so the picture in
the README is not a screenshot of it: it is this script's drawing of the layout's panels (the same
topics and fields, on the same time axis: the messages' log time, the vehicle's clock) from the
flight.mcap of a SITL flight.

    python scripts/foxglove_panels.py --layout docs/foxglove-layout.json
    python scripts/foxglove_panels.py --png docs/foxglove-panels.png [runs/.../flight.mcap]

Without a flight.mcap it flies one: the ``steps`` mission on the SITL in lockstep, RM-ISMC.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# (panel id, title, kind, [(topic.field, label)]); kind Plot or StateTransitions (Foxglove's panels)
PANELS = [
    ("Plot!velocity-forward", "Forward velocity (m/s)", "Plot", [
        ("/flightctl/velocity/forward.v_fwd_mps", "measured"), ("/flightctl/velocity/forward.target_fwd_mps", "target"),
        ("/flightctl/velocity/forward.ref_fwd_v_mps", "reference")]),
    ("Plot!velocity-right", "Right velocity (m/s)", "Plot", [
        ("/flightctl/velocity/right.v_right_mps", "measured"), ("/flightctl/velocity/right.target_right_mps", "target"),
        ("/flightctl/velocity/right.ref_right_v_mps", "reference")]),
    ("Plot!attitude", "Attitude and setpoint (rad)", "Plot", [
        ("/flightctl/attitude.roll_rad", "roll"), ("/flightctl/attitude.roll_sp_rad", "roll setpoint"),
        ("/flightctl/attitude.pitch_rad", "pitch"), ("/flightctl/attitude.pitch_sp_rad", "pitch setpoint")]),
    ("Plot!sliding", "Sliding variable", "Plot", [
        ("/flightctl/sliding.sigma_fwd", "sigma forward"), ("/flightctl/sliding.sigma_right", "sigma right")]),
    ("Plot!control", "Control and equivalent control (rad)", "Plot", [
        ("/flightctl/sliding.u_fwd_rad", "u forward"), ("/flightctl/sliding.u_eq_fwd_rad", "u_eq forward"),
        ("/flightctl/sliding.u_right_rad", "u right"), ("/flightctl/sliding.u_eq_right_rad", "u_eq right")]),
    ("Plot!estimate", "Estimate: velocity (m/s) and acceleration (m/s2)", "Plot", [
        ("/flightctl/estimate.est_fwd_v_mps", "v forward"), ("/flightctl/estimate.est_right_v_mps", "v right"),
        ("/flightctl/estimate.est_fwd_a_mps2", "a forward"), ("/flightctl/estimate.est_right_a_mps2", "a right")]),
    ("Plot!altitude", "Height z (m, NED: down) and thrust", "Plot", [
        ("/flightctl/altitude.z_m", "z"), ("/flightctl/altitude.thrust_norm", "thrust"),
        ("/flightctl/altitude.hover_thrust", "hover thrust")]),
    ("Plot!loop", "Loop health (s)", "Plot", [
        ("/flightctl/loop.tick_lateness_s", "tick lateness"), ("/flightctl/loop.latency_s", "telemetry to setpoint")]),
    ("StateTransitions!state", "Flight state and mode", "StateTransitions", [
        ("/flightctl/state.state", "state"), ("/flightctl/state.mode", "mode")]),
]
COLUMNS = 3


def _config(title: str, kind: str, paths: list[tuple[str, str]]) -> dict:
    if kind == "StateTransitions":
        return {"foxglovePanelTitle": title, "isSynced": True,
                "paths": [{"value": p, "label": label, "timestampMethod": "receiveTime"} for p, label in paths]}
    return {"foxglovePanelTitle": title, "paths": [{"value": p, "label": label, "enabled": True,
                                                    "timestampMethod": "receiveTime"} for p, label in paths],
            "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "showPlotValuesInLegend": False, "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240}


def _split(items: list, direction: str):
    """Foxglove's layout tree: nested binary splits, each part an equal share."""
    if len(items) == 1:
        return items[0]
    return {"first": items[0], "second": _split(items[1:], direction), "direction": direction,
            "splitPercentage": 100.0 / len(items)}


def layout() -> dict:
    """The Foxglove layout (File > Import layout in the app)."""
    ids = [p[0] for p in PANELS]
    rows = [_split(ids[i:i + COLUMNS], "row") for i in range(0, len(ids), COLUMNS)]
    return {"configById": {pid: _config(title, kind, paths) for pid, title, kind, paths in PANELS},
            "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": _split(rows, "column")}


def _fly_steps(folder: Path) -> Path:
    from sitl.runner import SitlProcess

    with SitlProcess(speed="max", lockstep=True, gcs=False, lockstep_timeout_s=3.0) as sitl:
        r = subprocess.run([sys.executable, "-m", "flightctl", "fly", "--connect", f"udpin:127.0.0.1:{sitl.client_port}",
                            "--gains", "sitl_hexa960", "--clock", "lockstep", "--takeoff", "5", "--mission", "steps",
                            "--out", str(folder), "--no-live"], cwd=REPO, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"the SITL flight failed: {r.stderr[-1000:]}")
    return folder / "flight.mcap"


def draw(mcap: Path, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from flightctl.viewer.mcap_record import read_mcap_series

    series = read_mcap_series(mcap)
    t0 = min(t[0] for t, _ in series.values() if len(t))
    n_rows = -(-len(PANELS) // COLUMNS)
    fig, axes = plt.subplots(n_rows, COLUMNS, figsize=(6 * COLUMNS, 3.2 * n_rows), sharex=True)
    for ax, (_, title, kind, paths) in zip(axes.flat, PANELS):
        for path, label in paths:
            topic, field = path.rsplit(".", 1)
            t, docs = series[topic]
            x = (np.asarray(t) - t0) / 1e9
            values = [d.get(field) for d in docs]
            if kind == "StateTransitions":
                names = list(dict.fromkeys(v for v in values if v is not None))
                level = 1 if label == "state" else 0
                for i, name in enumerate(names):
                    on = np.array([v == name for v in values])
                    ax.fill_between(x, level, level + 0.8, where=on, step="post", alpha=0.6,
                                    label=f"{label}: {name}", color=f"C{(i + 3 * level) % 10}")
                ax.set_yticks([0.4, 1.4], ["mode", "state"])
                ax.set_ylim(-0.1, 3.2)  # room above the bars for the legend
            else:
                y = np.array([np.nan if v is None else v for v in values], dtype=float)
                ax.plot(x, y, label=label, linewidth=1.0)
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
        if kind == "StateTransitions":
            ax.legend(fontsize=6, loc="upper center", ncol=4)
        else:
            ax.legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("vehicle time (s), from the first message")
    fig.suptitle(f"flightctl panels (docs/foxglove-layout.json) drawn from {mcap.name}: the steps mission on the "
                 "SITL, RM-ISMC (matplotlib, not the Foxglove app)", fontsize=11)
    fig.tight_layout()
    fig.savefig(png, dpi=80)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mcap", nargs="?", type=Path, help="a flight.mcap (default: fly the steps mission on the SITL)")
    ap.add_argument("--layout", type=Path, help="write the Foxglove layout JSON here")
    ap.add_argument("--png", type=Path, help="draw the panels from the flight.mcap into this PNG")
    args = ap.parse_args()
    if args.layout:
        args.layout.write_text(json.dumps(layout(), indent=2) + "\n", encoding="utf-8")
    if args.png:
        with tempfile.TemporaryDirectory() as tmp:
            draw(args.mcap or _fly_steps(Path(tmp) / "run"), args.png)
    if not (args.layout or args.png):
        ap.error("give --layout and/or --png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
