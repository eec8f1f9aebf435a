"""Tracking metrics over time series (pure numpy)."""

from __future__ import annotations

import numpy as np


def tracking_error_stats(target: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    """Mean and variance of the tracking error ``r - v`` (the paper's Tables 3 and 4)."""
    e = np.asarray(target) - np.asarray(v)
    return float(np.mean(e)), float(np.var(e))


def settle_time_s(t: np.ndarray, v: np.ndarray, final: float, band: float = 0.02) -> float:
    """First time after which ``v`` stays within ``band`` (relative) of ``final``; inf if never."""
    tol = abs(final) * band if final else band
    outside = np.nonzero(np.abs(v - final) > tol)[0]
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    return float(t[last + 1]) if last + 1 < len(t) else float("inf")


def rise_time_s(t: np.ndarray, v: np.ndarray, final: float, fraction: float = 0.9, start_s: float = 0.0) -> float:
    """Time from ``start_s`` until ``v`` first reaches ``fraction`` of ``final``; inf if never."""
    mask = (t >= start_s) & (np.sign(final) * v >= abs(final) * fraction)
    idx = np.nonzero(mask)[0]
    return float(t[idx[0]] - start_s) if idx.size else float("inf")


def overshoot_fraction(v: np.ndarray, final: float) -> float:
    """Peak excursion beyond ``final`` relative to ``|final|`` (0 when none)."""
    if final == 0:
        return 0.0
    return max(0.0, float(np.max(np.sign(final) * v) - abs(final)) / abs(final))


def sign_changes(x: np.ndarray) -> int:
    """How often the sign of ``x`` flips (zeros are skipped): a chattering count for du."""
    s = np.sign(np.asarray(x))
    s = s[s != 0]
    return int(np.count_nonzero(s[1:] != s[:-1]))


def step_metrics(t: np.ndarray, target: np.ndarray, v: np.ndarray, u: np.ndarray, steady_window_s: float = 3.0) -> dict:
    """Step-response figures against the final target value."""
    final = float(target[-1])
    steady = t >= t[-1] - steady_window_s
    du = np.diff(u[steady])
    mean_e, var_e = tracking_error_stats(target, v)
    return {
        "final_target_mps": final,
        "settle_2pct_s": settle_time_s(t, v, final, 0.02),
        "rise_90pct_s": rise_time_s(t, v, final, 0.9, float(t[np.argmax(target != 0)]) if np.any(target) else 0.0),
        "overshoot": overshoot_fraction(v, final),
        "peak_abs_u_rad": float(np.max(np.abs(u))),
        "steady_error_mps": float(np.mean(np.abs(target[steady] - v[steady]))),
        "steady_rms_error_mps": float(np.sqrt(np.mean((target[steady] - v[steady]) ** 2))),
        "steady_du_sign_changes": sign_changes(du[np.abs(du) > 1e-9]),
        "mean_error_mps": mean_e,
        "var_error": var_e,
    }
