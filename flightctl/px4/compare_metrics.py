"""The comparison's figures for one flight record (pure: a flight record in, numbers out).

On top of :func:`flightctl.run_metrics.flight_metrics` (t90, overshoot, steady RMS per step): the
RMS error on the sine pieces, the attitude oscillation in hover (broadband above 0.3 Hz and in
PX4's dead-time band), and the control periods a loaded machine skipped.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def sine_rms(record: Path) -> float:
    """RMS tracking error over the sine pieces of the mission (a moving target)."""
    from flightctl.run_metrics import load_mission_rows

    d = load_mission_rows(record)
    r = np.column_stack([d["target_vn_mps"], d["target_ve_mps"]])
    v = np.column_stack([d["vn_mps"], d["ve_mps"]])
    changed = np.zeros(len(r), dtype=bool)
    changed[1:] = np.any(np.abs(np.diff(r, axis=0)) > 1e-9, axis=1)
    # moving: the target changed on this tick and on the one before (a sine piece); a step's edge
    # changes on one tick only (counting it added a 5 m/s error per step to the sine's RMS)
    moving = changed.copy()
    moving[1:] &= changed[:-1]
    moving[:1] = False  # (a record without mission ticks, never flown, has no first tick)
    if moving.sum() < 10:
        return math.nan
    e = r[moving] - v[moving]
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def oscillation_amplitude(x: np.ndarray, dt_s: float = 0.02, cutoff_hz: float = 0.3, edge_s: float = 0.5,
                          band_hz: tuple[float, float] | None = None) -> float:
    """Amplitude of the oscillation in ``x``: ``sqrt(2)`` times its RMS after a zero-phase
    high-pass (second-order Butterworth at ``cutoff_hz``, run forwards and back: gain
    ``1 / (1 + (f_c / f)^4)``), which passes 0.7 Hz and above within 4 % and takes out a lean
    held against wind, a drift and a slow wander (0.08 Hz: gain 0.005). A sinusoid of amplitude
    A at 1 Hz or above gives A within 1 %. ``edge_s`` at each end (the filter's start) is left out.
    With ``band_hz = (lo, hi)`` a band-pass (the same Butterworth, forwards and back) instead:
    the oscillation in that band only (a sinusoid at the band's geometric centre gives A).
    """
    from scipy.signal import butter, sosfiltfilt

    x = np.asarray(x, dtype=float)
    edge = int(round(edge_s / dt_s))
    if x.size < 2 * edge + 8:
        return math.nan
    k = np.arange(x.size)
    x = x - np.polyval(np.polyfit(k, x, 1), k)  # the filter's padding then starts from a level signal
    if band_hz is None:
        sos = butter(2, cutoff_hz, btype="highpass", fs=1.0 / dt_s, output="sos")
    else:
        sos = butter(2, band_hz, btype="bandpass", fs=1.0 / dt_s, output="sos")
    fast = sosfiltfilt(sos, x)[edge:x.size - edge]
    return float(math.sqrt(2.0) * np.sqrt(np.mean(fast ** 2)))


def dominant_frequency_hz(x: np.ndarray, dt_s: float) -> float:
    """The frequency of the largest spectral line of ``x`` above 0.5 Hz (mean and trend removed), 0 if flat."""
    x = np.asarray(x, dtype=float)
    if x.size < 8:
        return math.nan
    k = np.arange(x.size)
    x = x - np.polyval(np.polyfit(k, x, 1), k)
    spectrum = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    freq = np.fft.rfftfreq(x.size, dt_s)
    band = freq > 0.5
    if not band.any() or spectrum[band].max() <= 0.0:
        return 0.0
    return float(freq[band][int(np.argmax(spectrum[band]))])


# PX4's attitude dead time (~0.115 s) against a design without it: a 2-2.3 Hz hover oscillation
DEAD_TIME_BAND_HZ = (1.5, 3.0)


def hover_oscillation(record: Path, settle_s: float = 2.0, min_s: float = 3.0) -> dict:
    """The attitude oscillation while hovering: every piece of the mission with a zero target, from
    ``settle_s`` after it starts (the stop is over) to its end, if that leaves ``min_s``.

    ``amplitude_rad``: the largest of roll's and pitch's :func:`oscillation_amplitude` over the
    pieces (the time-weighted RMS over pieces of each, then the larger axis); ``band_amplitude_rad``
    the same in :data:`DEAD_TIME_BAND_HZ` only; ``freq_hz`` the dominant frequency of the larger
    axis in the longest piece; ``seconds`` the hover time measured.
    """
    from flightctl.run_metrics import load_mission_rows

    d = load_mission_rows(record)
    t = d["t_s"]
    hover = np.hypot(d["target_vn_mps"], d["target_ve_mps"]) < 1e-9
    edges = np.flatnonzero(np.diff(np.concatenate(([0], hover.astype(int), [0]))))
    pieces = []
    for a, b in zip(edges[::2], edges[1::2]):
        keep = np.arange(a, b)[t[a:b] >= t[a] + settle_s]
        if keep.size and t[keep[-1]] - t[keep[0]] >= min_s:
            pieces.append(keep)
    if not pieces:
        return {"amplitude_rad": math.nan, "band_amplitude_rad": math.nan, "freq_hz": math.nan, "seconds": 0.0}
    longest = max(pieces, key=len)
    dt = float(np.median(np.diff(t[longest])))
    w = np.array([p.size for p in pieces], dtype=float)

    def over_pieces(axis: str, band_hz=None) -> float:
        amps = np.array([oscillation_amplitude(d[axis][p], dt, band_hz=band_hz) for p in pieces])
        return float(np.sqrt(np.sum(w * amps ** 2) / np.sum(w)))

    out = {axis: over_pieces(axis) for axis in ("roll_rad", "pitch_rad")}
    worst = max(out, key=out.get)
    return {"amplitude_rad": out[worst], "roll_amplitude_rad": out["roll_rad"], "pitch_amplitude_rad": out["pitch_rad"],
            "band_amplitude_rad": max(over_pieces(axis, DEAD_TIME_BAND_HZ) for axis in ("roll_rad", "pitch_rad")),
            "freq_hz": dominant_frequency_hz(d[worst][longest], dt),
            "seconds": float(sum(t[p[-1]] - t[p[0]] for p in pieces))}


def skipped_periods(record: Path, dt_s: float = 0.02) -> float:
    """Fraction of OFFBOARD mission ticks more than 1.5 periods of PX4 time after the previous one.

    A loaded machine that cannot keep up with PX4 at the speed factor skips control periods;
    the controllers are discrete designs at 50 Hz, so such a flight says less about them.
    """
    from flightctl.run_metrics import load_mission_rows

    t = load_mission_rows(record)["t_s"]
    return float(np.mean(np.diff(t) > 1.5 * dt_s)) if t.size > 2 else math.nan


GROUND_TRUTH_TOPIC = "vehicle_local_position_groundtruth"  # what PX4 SIH simulates, beside what EKF2 estimates


def ground_truth(record: Path, ulog: Path | None) -> dict:
    """The flight against PX4 SIH's own truth: the vehicle's simulated velocity (the ULog's
    :data:`GROUND_TRUTH_TOPIC`, on the record's vehicle clock, which is PX4's boot time) beside the
    estimate the controllers flew on (``vn_mps``/``ve_mps``, EKF2's LOCAL_POSITION_NED).

    ``true_steps``: the record's constant-target pieces (:func:`~flightctl.run_metrics.piece_figures`)
    with the true velocity; ``floor_steps``: the same pieces flown by a vehicle exactly on its target
    (its estimate is the target plus the estimator's error, ``r + v - v_true``), whose steady RMS is
    the estimator's own error over each steady window; ``ekf_error_rms_mps``: RMS of |estimate -
    truth| over the mission (m/s), the estimator's own error, under any steady RMS measured on the
    estimate. Empty without a ULog that has the topic (a real vehicle has no ground truth).
    """
    from flightctl.run_metrics import load_mission_rows

    if ulog is None or not Path(ulog).exists():
        return {}
    from pyulog import ULog

    try:
        (truth,) = [d.data for d in ULog(str(ulog), [GROUND_TRUTH_TOPIC]).data_list if d.multi_id == 0]
    except (ValueError, OSError, IndexError):  # no such topic (not SIH), or an unreadable file
        return {}
    d = load_mission_rows(record)
    if d["t_s"].size < 10:
        return {}
    return against_truth(d, truth["timestamp"] * 1e-6, truth["vx"], truth["vy"])


def against_truth(d: dict, t_truth_s: np.ndarray, true_vn_mps: np.ndarray, true_ve_mps: np.ndarray) -> dict:
    """:func:`ground_truth`'s figures from the record's mission rows ``d``
    (:func:`~flightctl.run_metrics.load_mission_rows`) and the true velocity on the vehicle's clock."""
    from flightctl.run_metrics import piece_figures

    tv = d["vehicle_time_s"]
    true_v = np.column_stack([np.interp(tv, t_truth_s, true_vn_mps), np.interp(tv, t_truth_s, true_ve_mps)])
    v = np.column_stack([d["vn_mps"], d["ve_mps"]])
    r = np.column_stack([d["target_vn_mps"], d["target_ve_mps"]])
    inside = (tv >= t_truth_s[0]) & (tv <= t_truth_s[-1])
    true_v[~inside] = math.nan  # a log that ended first (PX4 stopped before its last chunk) is not held flat
    return {"true_steps": piece_figures(d["t_s"], true_v, r),
            # the same pieces (the same target) for a vehicle whose true velocity is the target
            "floor_steps": piece_figures(d["t_s"], r + (v - true_v), r),
            "ekf_error_rms_mps": float(np.sqrt(np.mean(np.sum((v - true_v)[inside] ** 2, axis=1))))}


def _moves_and_stops(steps: list[dict]) -> tuple[list[int], list[int]]:
    """Indices of the 5 m/s steps and of the stops back to hover among a flight's pieces."""
    moves = [i for i, s in enumerate(steps) if np.linalg.norm(s["target_ned_mps"]) > 0.5]
    stops = [i for i, s in enumerate(steps) if np.linalg.norm(s["target_ned_mps"]) <= 0.5 and s["step_mps"] > 0.5]
    return moves, stops


def summarize(summary: dict, record: Path) -> dict:
    """The comparison's figures for one flight (with PX4 SIH's ground truth where its ULog has it)."""
    m = summary["metrics"]
    steps = m.get("steps", [])
    i_moves, i_stops = _moves_and_stops(steps)
    moves, stops = [steps[i] for i in i_moves], [steps[i] for i in i_stops]
    both = moves + stops
    hover = hover_oscillation(record)

    def mean(key, items):
        vals = [s[key] for s in items]
        return float(np.mean(vals)) if vals else math.nan

    return {
        "exit_code": summary["exit_code"],
        "exit_reason": summary["exit_reason"],
        "not_flown": summary.get("not_flown", []),  # earlier attempts PX4 did not let start
        "t90_s": mean("t90_s", moves),
        "t90_max_s": max((s["t90_s"] for s in moves), default=math.nan),
        "t90_stop_s": mean("t90_s", stops),
        "overshoot_mps": max((s["overshoot_mps"] for s in both), default=math.nan),
        "steady_rms_mps": mean("steady_rms_mps", both),
        "steady_rms_moving_mps": mean("steady_rms_mps", moves),
        "sine_rms_mps": sine_rms(record),
        "rms_error_mps": m.get("rms_error_mps", math.nan),
        "error_mean_mps": m.get("error_mean_mps", math.nan),
        "error_var": m.get("error_var", math.nan),
        "peak_tilt_deg": math.degrees(m.get("peak_tilt_rad", math.nan)),
        "altitude_max_dev_m": m.get("altitude_max_dev_m", math.nan),
        "skipped_periods": skipped_periods(record),
        "hover_osc_rad": hover["amplitude_rad"],
        "hover_osc_freq_hz": hover["freq_hz"],
        "hover_osc_band_rad": hover["band_amplitude_rad"],
        "steps": steps,
    } | _truth_figures(record, summary, steps, i_moves + i_stops)


def _truth_figures(record: Path, summary: dict, steps: list[dict], both: list[int]) -> dict:
    """``true_steady_rms_mps`` (the steady RMS of the same pieces on the true velocity),
    ``ekf_steady_floor_mps`` (the steady RMS on the estimate of a vehicle exactly on its target: below
    it, a loop holds the estimate by moving the vehicle with the estimator's error) and
    ``ekf_error_rms_mps`` (:func:`ground_truth`), NaN where there is no ground truth."""
    ulogs = summary.get("ulogs") or []
    truth = ground_truth(record, Path(ulogs[-1]) if ulogs else None)
    true_steps = truth.get("true_steps", [])
    if len(true_steps) != len(steps) or not both:
        return {"true_steady_rms_mps": math.nan, "ekf_steady_floor_mps": math.nan,
                "ekf_error_rms_mps": truth.get("ekf_error_rms_mps", math.nan)}
    floor = truth["floor_steps"]
    return {"true_steady_rms_mps": float(np.mean([true_steps[i]["steady_rms_mps"] for i in both])),
            "ekf_steady_floor_mps": float(np.mean([floor[i]["steady_rms_mps"] for i in both])),
            "ekf_error_rms_mps": truth["ekf_error_rms_mps"]}
