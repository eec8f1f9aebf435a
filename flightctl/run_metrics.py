"""Metrics of a flown mission from its flight record (the paper's Table 4 and step figures).

Tracking error is ``e = r - v`` against the raw target ``r`` (as the paper's Tables 3-4), on
the mission's main axis for the signed mean/variance, and as the horizontal vector for the
absolute figures. Step figures are computed per constant-target piece of the mission.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


def load_mission_rows(path: Path) -> dict[str, np.ndarray]:
    """The OFFBOARD mission ticks of a flight record (``flight.csv``, or the rows ``flight.mcap``
    holds) as float arrays (t from mission start)."""
    from flightctl.viewer.mcap_record import open_record

    cols = ("t_s", "vn_mps", "ve_mps", "target_vn_mps", "target_ve_mps", "roll_rad", "pitch_rad", "z_m",
            "x_m", "y_m", "u_fwd_rad", "u_right_rad", "sigma_fwd", "sigma_right", "ref_fwd_v_mps", "ref_right_v_mps",
            "roll_sp_rad", "pitch_sp_rad", "thrust_norm", "est_fwd_a_mps2", "est_right_a_mps2", "yaw_rad",
            "vehicle_time_s")
    out: dict[str, list] = {c: [] for c in cols}
    with open_record(path) as f:
        for row in csv.DictReader(f):
            if row["state"] != "mission" or row["mode"] != "OFFBOARD" or not row["vn_mps"] or not row["sent"] == "1":
                continue
            for c in cols:
                v = row.get(c, "")
                out[c].append(float(v) if v not in ("", None) else math.nan)
    arr = {c: np.asarray(v, dtype=float) for c, v in out.items()}
    if arr["t_s"].size:
        arr["t_s"] = arr["t_s"] - arr["t_s"][0]
    return arr


def _pieces(target: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [i, j) where the 2-D target stays constant (steps and holds)."""
    change = np.nonzero(np.any(np.abs(np.diff(target, axis=0)) > 1e-9, axis=1))[0] + 1
    bounds = [0, *change.tolist(), len(target)]
    return [(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b - a > 1]


def step_figures(t, v, target, start_v) -> dict:
    """t90, overshoot and steady RMS of one constant-target piece (2-D vectors)."""
    goal = target[0]
    change = goal - start_v
    size = float(np.linalg.norm(change))
    progress = (v - start_v) @ change / size if size > 1e-6 else np.zeros(len(v))
    reached = np.nonzero(progress >= 0.9 * size)[0] if size > 0.5 else np.array([0])
    t90 = float(t[reached[0]] - t[0]) if reached.size else math.inf
    overshoot = float(max(0.0, np.max(progress) - size)) if size > 0.5 else 0.0
    steady = t >= t[-1] - 2.0
    err = np.linalg.norm(v[steady] - goal, axis=1)
    return {"target_ned_mps": goal.tolist(), "step_mps": size, "t90_s": t90, "overshoot_mps": overshoot,
            "steady_rms_mps": float(np.sqrt(np.mean(err ** 2))), "duration_s": float(t[-1] - t[0])}


def piece_figures(t: np.ndarray, v: np.ndarray, r: np.ndarray) -> list[dict]:
    """:func:`step_figures` of every constant-target piece of at least 2.5 s (velocity ``v`` and
    target ``r`` as N x 2 arrays, north and east)."""
    return [step_figures(t[a:b], v[a:b], r[a:b], v[a]) for a, b in _pieces(r) if t[b - 1] - t[a] >= 2.5]


def flight_metrics(path: Path) -> dict:
    d = load_mission_rows(path)
    t = d["t_s"]
    if t.size < 10:
        return {"ticks": int(t.size), "error": "no OFFBOARD mission in this record"}
    v = np.column_stack([d["vn_mps"], d["ve_mps"]])
    r = np.column_stack([d["target_vn_mps"], d["target_ve_mps"]])
    e = r - v
    axis = int(np.argmax(np.var(r, axis=0) + np.mean(np.abs(r), axis=0)))
    tilt = np.hypot(d["roll_rad"], d["pitch_rad"])
    steps = piece_figures(t, v, r)
    alt = -d["z_m"]
    return {
        "ticks": int(t.size),
        "duration_s": float(t[-1]),
        "main_axis": ("north", "east")[axis],
        "error_mean_mps": float(np.mean(e[:, axis])),  # the paper's Table 4 (signed, r - v)
        "error_var": float(np.var(e[:, axis])),
        "abs_error_mean_mps": float(np.mean(np.linalg.norm(e, axis=1))),
        "rms_error_mps": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))),
        "peak_tilt_rad": float(np.max(tilt)),
        "altitude_max_dev_m": float(np.max(np.abs(alt - alt[0]))),
        "steps": steps,
    }
