"""Reports of flown runs: plots (PNG), a markdown and an HTML page, Table 4 for payload runs.

``write_report(run_dirs, out_dir)`` reads each run folder (``run.json`` + ``flight.csv``, or
``flight.mcap`` where the CSV is not there),
draws the paper's views (target / reference / velocity, acceleration, controller output and
sliding variable, position track) and writes ``report.md`` and ``report.html``.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from flightctl.run_metrics import flight_metrics, load_mission_rows  # noqa: E402

# the paper's Table 4 (flight, Y axis): mean / variance of the tracking error, and changes with payload
PAPER_TABLE4 = {"A": {"mean": 0.1079, "var": 3.0885, "d_mean": 0.0122, "d_var": 0.5324},
                "C": {"mean": 0.0759, "var": 4.1935, "d_mean": 0.0019, "d_var": 0.1696}}
METHOD_LETTER = {"pid": "A", "lqr-ismc": "B", "rmismc": "C"}


class ReportError(ValueError):
    """A run folder that cannot be reported on (one line)."""


def load_run(run_dir: Path) -> dict:
    run_dir = Path(run_dir)
    meta_path, rec = run_dir / "run.json", run_dir / "flight.csv"
    if not rec.exists() and (run_dir / "flight.mcap").exists():
        rec = run_dir / "flight.mcap"  # the same record, from its topics (flightctl/viewer/mcap_record.py)
    if not meta_path.exists() or not rec.exists():
        raise ReportError(f"{run_dir}: not a run folder (needs run.json and flight.csv or flight.mcap)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise ReportError(f"{meta_path}: not valid JSON ({exc.msg})") from None
    if not isinstance(meta, dict):
        raise ReportError(f"{meta_path}: not a run summary (a JSON object)")
    # any run folder: `mission run` and `fly` write every field read here; a `serve` flight has no
    # label, mission or metrics, and one killed in the air only {"status": "flying"}: the record
    # has the rest
    for key, default in (("label", run_dir.name), ("controller", "unknown"), ("mission", "unknown"),
                         ("exit_reason", meta.get("status", "unknown"))):
        if not isinstance(meta.get(key), str):
            meta[key] = default
    meta.setdefault("exit_code", None)
    from flightctl.viewer.mcap_record import McapRecordError

    try:
        if not isinstance(meta.get("metrics"), dict):
            meta["metrics"] = flight_metrics(rec)
        meta["rows"] = load_mission_rows(rec)
    except McapRecordError as exc:
        raise ReportError(str(exc)) from None
    meta["dir"] = run_dir
    return meta


def _num(x, spec: str) -> str:
    """A figure of run.json: strict JSON writes NaN (a step too short to reach 90 %) as null."""
    return "-" if x is None else format(x, spec)


def plot_run(run: dict, path: Path) -> None:
    d = run["rows"]
    t = d["t_s"]
    yaw = d["yaw_rad"]
    fig, axes = plt.subplots(5, 1, figsize=(9, 12), sharex=True)
    ax = axes[0]
    for comp, (name, col) in enumerate((("north", "vn_mps"), ("east", "ve_mps"))):
        ax.plot(t, d[f"target_{col[:2]}_mps"], "--", lw=1, label=f"target {name}")
        ax.plot(t, d[col], lw=1.2, label=f"v {name}")
    # the reference-model velocity is per heading axis: rotate it back to NED for the plot
    c, s = np.cos(yaw), np.sin(yaw)
    ref_n = c * d["ref_fwd_v_mps"] - s * d["ref_right_v_mps"]
    ref_e = s * d["ref_fwd_v_mps"] + c * d["ref_right_v_mps"]
    if run["controller"] == "rmismc":
        ax.plot(t, ref_n, ":", lw=1, label="reference north")
        ax.plot(t, ref_e, ":", lw=1, label="reference east")
    ax.set_ylabel("velocity (m/s)")
    ax.legend(ncol=3, fontsize=7)
    axes[1].plot(t, d["est_fwd_a_mps2"], label="forward")
    axes[1].plot(t, d["est_right_a_mps2"], label="right")
    axes[1].set_ylabel("est. accel (m/s²)")
    axes[1].legend(fontsize=7)
    axes[2].plot(t, d["u_fwd_rad"], label="u forward")
    axes[2].plot(t, d["u_right_rad"], label="u right")
    axes[2].plot(t, np.hypot(d["roll_rad"], d["pitch_rad"]), "k", lw=0.8, label="tilt")
    axes[2].set_ylabel("controller output (rad)")
    axes[2].legend(fontsize=7)
    axes[3].plot(t, d["sigma_fwd"], label="sigma forward")
    axes[3].plot(t, d["sigma_right"], label="sigma right")
    axes[3].set_ylabel("sliding variable")
    axes[3].legend(fontsize=7)
    axes[4].plot(t, -d["z_m"], label="altitude")
    axes[4].set_ylabel("altitude (m)")
    axes[4].set_xlabel("mission time (s)")
    axes[0].set_title(f"{run['label']}: {run['mission']} ({_vehicle_text(run)})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_tracks(runs: list[dict], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 6))
    for run in runs:
        d = run["rows"]
        ax.plot(d["y_m"] - d["y_m"][0], d["x_m"] - d["x_m"][0], lw=1, label=run["label"])
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.axis("equal")
    ax.legend(fontsize=8)
    ax.set_title("position track (from the mission start)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _vehicle_text(run: dict) -> str:
    s = run.get("sitl")
    if not s:
        return run.get("connect", "vehicle")
    bits = [f"payload {s['payload_kg']:g} kg" if s["payload_kg"] else "no payload"]
    if s.get("wind_mps"):
        bits.append(f"wind {s['wind_mps']:g} m/s, gust {s['gust_mps']:g}")
    if s.get("cg_offset_m"):
        bits.append(f"CG offset {s['cg_offset_m']}")
    return ", ".join(bits)


def position_error_stats(run: dict) -> dict:
    """Horizontal distance from the take-over point (hover missions)."""
    d = run["rows"]
    dist = np.hypot(d["x_m"] - d["x_m"][0], d["y_m"] - d["y_m"][0])
    settled = dist[d["t_s"] >= 10.0]  # after the hand-over transient
    return {"max_m": float(np.max(dist)), "mean_m": float(np.mean(dist)), "p95_m": float(np.percentile(dist, 95)),
            "max_after_10s_m": float(np.max(settled)) if settled.size else math.nan}


def table4(runs: list[dict]) -> dict:
    """Table 4 per controller: without payload, and the change with payload (abs and %)."""
    out = {}
    for ctl in sorted({r["controller"] for r in runs}):
        base = [r for r in runs if r["controller"] == ctl and not (r.get("sitl") or {}).get("payload_kg")]
        heavy = [r for r in runs if r["controller"] == ctl and (r.get("sitl") or {}).get("payload_kg")]
        if not base or not heavy:
            continue
        b, h = base[0]["metrics"], heavy[0]["metrics"]
        row = {"payload_kg": heavy[0]["sitl"]["payload_kg"]}
        for key in ("abs_error_mean_mps", "error_mean_mps", "error_var", "rms_error_mps"):
            row[key] = b[key]
            row[f"d_{key}"] = h[key] - b[key]
            row[f"pct_{key}"] = 100.0 * (h[key] - b[key]) / abs(b[key]) if b[key] else math.inf
        out[ctl] = row
    return out


def table4_markdown(t4: dict) -> str:
    lines = ["| method | mean abs error (m/s) | change with payload | mean error r-v (paper) | var | change in var |",
             "|---|---|---|---|---|---|"]
    for ctl, row in t4.items():
        letter = METHOD_LETTER.get(ctl, ctl)
        paper = PAPER_TABLE4.get(letter)
        p = (f" (paper {paper['mean']:.4f})", f" (paper {paper['var']:.4f})",
             f" (paper {100 * paper['d_var'] / paper['var']:+.1f} %)") if paper else ("", "", "")
        lines.append(
            f"| {letter} ({ctl}) | {row['abs_error_mean_mps']:.4f} | {row['d_abs_error_mean_mps']:+.4f} "
            f"({row['pct_abs_error_mean_mps']:+.1f} %) | {row['error_mean_mps']:+.4f}{p[0]} | "
            f"{row['error_var']:.4f}{p[1]} | {row['d_error_var']:+.4f} ({row['pct_error_var']:+.1f} %){p[2]} |")
    return "\n".join(lines)


def write_report(run_dirs: list[Path], out_dir: Path, title: str = "flightctl flight report") -> Path:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = [load_run(p) for p in run_dirs]
    md = [f"# {title}", ""]
    md += ["| run | controller | vehicle | exit | mean abs error (m/s) | RMS (m/s) | r-v mean | var | peak tilt (rad) | altitude dev (m) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for run in runs:
        m = run["metrics"]
        if "error" in m:
            md.append(f"| {run['label']} | {run['controller']} | {_vehicle_text(run)} | {run['exit_reason']} | {m['error']} |||||")
            continue
        md.append(f"| {run['label']} | {run['controller']} | {_vehicle_text(run)} | {run['exit_reason']} | "
                  f"{m['abs_error_mean_mps']:.4f} | {m['rms_error_mps']:.4f} | {m['error_mean_mps']:+.4f} | "
                  f"{m['error_var']:.4f} | {m['peak_tilt_rad']:.3f} | {m['altitude_max_dev_m']:.2f} |")
    md.append("")
    t4 = table4(runs)
    if t4:
        md += ["## Table 4: tracking error without and with payload", "", table4_markdown(t4), "",
               "Mean abs error is the mean of |r - v| (horizontal vector); 'r - v' columns are the paper's "
               "signed mean and variance on the mission's main axis.", ""]
    hover = [r for r in runs if r["mission"] == "hover" and "error" not in r["metrics"]]
    if hover:
        md += ["## Hover: distance from the take-over point", "",
               "| run | max (m) | max after the first 10 s (m) | mean (m) | p95 (m) |", "|---|---|---|---|---|"]
        for r in hover:
            s = position_error_stats(r)
            r["position"] = s
            md.append(f"| {r['label']} | {s['max_m']:.3f} | {s['max_after_10s_m']:.3f} | {s['mean_m']:.3f} | "
                      f"{s['p95_m']:.3f} |")
        md.append("")
    faulted = [r for r in runs if r.get("faults")]
    if faulted:
        md += ["## Faults applied by the SITL", "", "| run | fault | started (s, vehicle time) | ended (s) |", "|---|---|---|---|"]
        for r in faulted:
            for e in (e for e in r["faults"] if e["event"] == "start"):
                end = next((x["t_s"] for x in r["faults"] if x["event"] == "end" and x["index"] == e["index"]), None)
                md.append(f"| {r['label']} | {e['kind']} | {e['t_s']:.2f} | {'-' if end is None else format(end, '.2f')} |")
        md.append("")
    md += ["## Steps", "", "| run | target (N, E) | t90 (s) | overshoot (m/s) | steady RMS (m/s) |", "|---|---|---|---|---|"]
    for run in runs:
        for s in run["metrics"].get("steps", []):
            if s["step_mps"] > 0.5:
                md.append(f"| {run['label']} | {_num(s['target_ned_mps'][0], '+.2f')}, {_num(s['target_ned_mps'][1], '+.2f')} | "
                          f"{_num(s['t90_s'], '.2f')} | {_num(s['overshoot_mps'], '.3f')} | {_num(s['steady_rms_mps'], '.3f')} |")
    md += ["", "## Figures", ""]
    for i, run in enumerate(runs):
        png = f"run{i}_{run['label'].replace(' ', '_').replace('/', '_')}.png"
        if run["rows"]["t_s"].size:
            plot_run(run, out_dir / png)
            md.append(f"![{run['label']}]({png})")
    if any(r["rows"]["t_s"].size for r in runs):
        plot_tracks([r for r in runs if r["rows"]["t_s"].size], out_dir / "tracks.png")
        md.append("![tracks](tracks.png)")
    text = "\n".join(md) + "\n"
    (out_dir / "report.md").write_text(text, encoding="utf-8")
    (out_dir / "report.html").write_text(_html(title, text), encoding="utf-8")
    summary = {"runs": [{k: v for k, v in r.items() if k not in ("rows", "dir")} | {"dir": str(r["dir"])}
                        for r in runs], "table4": t4}
    (out_dir / "report.json").write_text(json.dumps(summary, indent=2, default=str), encoding="utf-8")
    return out_dir / "report.md"


def markdown_to_html(md: str, title: str) -> str:
    """The small subset of markdown the reports write (headings, tables, images, paragraphs) as HTML."""
    return _html(title, md)


def _html(title: str, md: str) -> str:
    """A small self-contained HTML rendering of the markdown (tables, headings, images)."""
    body, in_table = [], False
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [html.escape(c.strip()) for c in line.strip("|").split("|")]
            if set("".join(cells)) <= set("-: "):
                continue
            if not in_table:
                body.append("<table>")
                in_table = True
                body.append("<tr>" + "".join(f"<th>{c}</th>" for c in cells) + "</tr>")
            else:
                body.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
            continue
        if in_table:
            body.append("</table>")
            in_table = False
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{html.escape(line.lstrip('# '))}</h{level}>")
        elif line.startswith("!["):
            src = line[line.index("(") + 1:-1]
            body.append(f'<p><img src="{html.escape(src)}" style="max-width:100%"></p>')
        elif line.strip():
            body.append(f"<p>{html.escape(line)}</p>")
    if in_table:
        body.append("</table>")
    style = "body{font-family:sans-serif;max-width:1000px;margin:auto}table{border-collapse:collapse}td,th{border:1px solid #999;padding:3px 6px}"
    return f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{style}</style></head><body>{''.join(body)}</body></html>"
