"""Identification of one flight, axis by axis (pure: FlightData in, results out).

The paper's step 1: from the airborne, excited part of a flight fit the attitude closed loop
``K_att, T_att`` (attitude target -> attitude), then the drag ``C_v`` and the velocity latency
``t_d`` (measured attitude -> delayed velocity), per heading-frame axis:

- ``x`` (forward): ``theta = -pitch`` and ``v = v_fwd``; nose-down (negative PX4 pitch)
  accelerates forward, so the paper's ``v' = g theta`` needs the minus sign.
- ``y`` (right): ``theta = +roll`` and ``v = v_right``.

The NED velocity is rotated into the heading frame by the measured yaw. That frame turns with
the vehicle, so the velocity model on an axis gets the transport term of the rotating frame:
with ``r`` the yaw rate, ``v_fwd' = a_fwd + r v_right`` and ``v_right' = a_right - r v_fwd``.
It is a known input (measured yaw rate and the other axis' measured velocity) and enters the
fit as an attitude-equivalent drive ``theta_drive = theta + r v_right / g`` (x) or
``theta - r v_fwd / g`` (y). Without it a coordinated turn at 5 m/s looks like several degrees
of roll that produced no acceleration, and the lateral fit falls apart (X500 log, lateral
axis: R^2 0.47 without the term, 0.74 with it, same windows).

Data selection: airborne (armed and not landed) samples with attitude and setpoint, inside
``--from/--to``, lose ``TRIM_S`` at each end and are cut into windows of ``MIN_WINDOW_S`` to
``MAX_WINDOW_S``; only windows whose input is excited are fitted (setpoint std for the attitude,
velocity std for the velocity stage), unless none is, which is then warned about. Velocity
windows also need a valid velocity throughout, and one the model cannot explain on its own
(R^2 < ``MIN_R2``) is left out with a warning.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flightctl.ident.fit import (
    DRAG_BOUNDS_PER_S,
    K_ATT_BOUNDS,
    T_ATT_BOUNDS_S,
    T_D_BOUNDS_S,
    AttitudeFit,
    VelocityFit,
    fit_attitude,
    fit_velocity,
)
from flightctl.ident.signals import FlightData, Window, axis_attitude_rad, heading_frame_velocity_mps, split_windows, true_runs

AXES = ("x", "y")
MIN_WINDOW_S = 3.0
MAX_WINDOW_S = 20.0
TRIM_S = 1.0  # dropped at take-off, touch-down and around validity gaps
MIN_ATT_EXCITATION_RAD = np.radians(0.5)  # setpoint std below this: the loop is not excited
MIN_VEL_EXCITATION_MPS = 0.2  # velocity std below this: drag and latency are not seen
MIN_R2 = 0.5
MAX_REL_CI = 0.5  # a 95 % half-width above half the value: "poorly determined"


class IdentError(ValueError):
    """The data cannot give a fit (one line naming the axis and what is missing)."""


@dataclass(frozen=True)
class AxisSignals:
    """The signals of one axis on the grid (paper's sign convention, see module docstring)."""

    t_s: np.ndarray
    theta_sp_rad: np.ndarray
    theta_rad: np.ndarray
    theta_drive_rad: np.ndarray  # theta plus the rotating-frame term (rad), drives the velocity model
    v_mps: np.ndarray  # heading-frame velocity, NaN where invalid


@dataclass(frozen=True)
class AxisResult:
    """Everything identified on one axis.

    ``attitude`` is the delay-free first-order fit (the form of eq. 5, written to gains);
    ``attitude_delayed`` the same with a pure delay, as a diagnostic of how much of ``T_att`` is
    dead time. ``velocity`` is None when it was refused; ``velocity_error`` then says why.
    """

    axis: str
    signals: AxisSignals
    attitude_windows: tuple[Window, ...]
    attitude: AttitudeFit
    attitude_delayed: AttitudeFit
    velocity_windows: tuple[Window, ...]
    velocity: VelocityFit | None
    velocity_error: str | None
    warnings: tuple[str, ...] = field(default=())


def yaw_rate_rps(yaw_rad: np.ndarray, dt_s: float) -> np.ndarray:
    """Yaw rate (rad/s) by central differences of the (unwrapped) yaw."""
    yaw = np.asarray(yaw_rad, dtype=float)
    if yaw.size < 2:
        return np.zeros_like(yaw)
    return np.gradient(yaw, dt_s)


def axis_signals(data: FlightData, axis: str, gravity_mps2: float = 9.81) -> AxisSignals:
    """``theta_sp, theta, theta_drive`` and the heading-frame velocity of ``axis`` ('x' or 'y')."""
    v_fwd, v_right = heading_frame_velocity_mps(data.vn_mps, data.ve_mps, data.yaw_rad)
    theta = axis_attitude_rad(axis, data.roll_rad, data.pitch_rad)
    r = yaw_rate_rps(data.yaw_rad, data.dt_s)
    transport = r * v_right / gravity_mps2 if axis == "x" else -r * v_fwd / gravity_mps2
    return AxisSignals(
        t_s=data.t_s,
        theta_sp_rad=axis_attitude_rad(axis, data.roll_sp_rad, data.pitch_sp_rad),
        theta_rad=theta,
        theta_drive_rad=theta + transport,
        v_mps=v_fwd if axis == "x" else v_right,
    )


def time_mask(t_s: np.ndarray, t_from_s: float | None, t_to_s: float | None) -> np.ndarray:
    """Samples inside ``[t_from, t_to]`` (either end open when None)."""
    m = np.ones(t_s.shape, dtype=bool)
    if t_from_s is not None:
        m &= t_s >= t_from_s
    if t_to_s is not None:
        m &= t_s <= t_to_s
    return m


def _excited(windows: list[Window], threshold: float) -> tuple[list[Window], bool]:
    """The windows above the excitation threshold, or all of them (flag False) if none is."""
    strong = [w for w in windows if w.excitation >= threshold]
    return (strong, True) if strong else (windows, False)


def _longest_s(mask: np.ndarray, rate_hz: float) -> float:
    runs = true_runs(mask)
    return max((b - a for a, b in runs), default=0) / rate_hz


def _rel_warn(axis: str, name: str, value: float, ci: float, unit: str) -> list[str]:
    if not np.isfinite(ci) or (abs(value) > 0 and ci > MAX_REL_CI * abs(value)):
        return [f"axis {axis}: {name} poorly determined ({value:.3g} +/- {ci:.2g}{unit})"]
    return []


def _consistent_velocity_windows(
    sig: AxisSignals, windows: list[Window], dt_s: float, gravity_mps2: float, mass_kg: float
) -> tuple[list[Window], list[tuple[Window, float]]]:
    """Drop the velocity windows the model cannot explain even on their own.

    Each window is fitted alone first; one with ``R^2 < MIN_R2`` (e.g. a landing where the
    estimator's tilt and the measured velocity disagree, or an unmodelled gust) would pull the
    shared drag and latency to their bounds in the joint fit. Returns (kept, [(dropped, R^2)]);
    if no window passes, all are kept (and the joint fit's R^2 warns).
    """
    if len(windows) < 2:
        return windows, []
    scores = []
    for w in windows:
        # one start suffices to tell "fits" from "does not fit at all"
        alone = fit_velocity(
            [sig.theta_drive_rad[w.i0 : w.i1]], [sig.v_mps[w.i0 : w.i1]], dt_s, gravity_mps2, mass_kg, t_d_starts_s=(0.1,)
        )
        scores.append(alone.quality.r2)
    kept = [w for w, r2 in zip(windows, scores) if r2 >= MIN_R2]
    if not kept:
        return windows, []
    return kept, [(w, r2) for w, r2 in zip(windows, scores) if r2 < MIN_R2]


def _bound_warn(axis: str, name: str, value: float, bounds: tuple[float, float], unit: str) -> list[str]:
    """A warning when the optimum sits on a search bound: the data did not resolve the value."""
    lo, hi = bounds
    span = hi - lo
    if value <= lo + 1e-6 * span or value >= hi - 1e-6 * span:
        return [f"axis {axis}: {name} at its search bound ({value:.3g}{unit}, range {lo:g}-{hi:g}{unit}): not resolved by this data"]
    return []


def identify_axis(
    data: FlightData,
    axis: str,
    mass_kg: float,
    gravity_mps2: float,
    t_from_s: float | None = None,
    t_to_s: float | None = None,
    fit_velocity_stage: bool = True,
) -> AxisResult:
    """Fit the attitude loop and (unless ``fit_velocity_stage`` is False) drag and latency."""
    if axis not in AXES:
        raise IdentError(f"axis must be x or y (got {axis!r})")
    sig = axis_signals(data, axis, gravity_mps2)
    rate = data.rate_hz
    in_range = time_mask(data.t_s, t_from_s, t_to_s)
    if not np.any(in_range):
        raise IdentError(f"axis {axis}: no data between --from and --to (log covers 0 to {data.t_s[-1]:.1f} s)")
    flying = data.airborne & in_range
    if not np.any(flying):
        raise IdentError(f"axis {axis}: the vehicle is not airborne between --from and --to")
    att_mask = flying & data.attitude_ok
    windows = split_windows(att_mask, sig.theta_sp_rad, rate, MIN_WINDOW_S, MAX_WINDOW_S, TRIM_S)
    if not windows:
        raise IdentError(
            f"axis {axis}: no airborne stretch of {MIN_WINDOW_S + 2 * TRIM_S:.0f} s with attitude and setpoint"
            f" (longest {_longest_s(att_mask, rate):.1f} s)"
        )
    warnings: list[str] = []
    windows, ok = _excited(windows, MIN_ATT_EXCITATION_RAD)
    if not ok:
        best = max(w.excitation for w in windows)
        warnings.append(
            f"axis {axis}: attitude barely excited (setpoint std at most {np.degrees(best):.2f} deg"
            f" < {np.degrees(MIN_ATT_EXCITATION_RAD):.1f} deg); K_att and T_att are uncertain"
        )
    sp_w = [sig.theta_sp_rad[w.i0 : w.i1] for w in windows]
    th_w = [sig.theta_rad[w.i0 : w.i1] for w in windows]
    att = fit_attitude(sp_w, th_w, data.dt_s, with_delay=False)
    att_d = fit_attitude(sp_w, th_w, data.dt_s, with_delay=True)
    warnings += _bound_warn(axis, "K_att", att.k_att, K_ATT_BOUNDS, "")
    warnings += _bound_warn(axis, "T_att", att.t_att_s, T_ATT_BOUNDS_S, " s")
    warnings += _rel_warn(axis, "K_att", att.k_att, att.k_att_ci95, "")
    warnings += _rel_warn(axis, "T_att", att.t_att_s, att.t_att_ci95_s, " s")
    if att.quality.r2 < MIN_R2:
        warnings.append(f"axis {axis}: attitude model explains little (R^2 {att.quality.r2:.2f})")

    vel, vel_err, vel_windows = None, None, []
    if fit_velocity_stage:
        vel_mask = att_mask & np.isfinite(sig.v_mps)
        if not np.any(flying & np.isfinite(sig.v_mps)):
            vel_err = (
                f"axis {axis}: no valid horizontal velocity while airborne"
                f" ({data.velocity_source}: no usable sample in {flying.sum() / rate:.0f} s of flight)"
            )
        else:
            vel_windows = split_windows(vel_mask, sig.v_mps, rate, MIN_WINDOW_S, MAX_WINDOW_S, TRIM_S)
            if not vel_windows:
                vel_err = (
                    f"axis {axis}: valid horizontal velocity only in short stretches"
                    f" (longest {_longest_s(vel_mask, rate):.1f} s; {data.velocity_source})"
                )
        if vel_err is None:
            vel_windows, ok = _excited(vel_windows, MIN_VEL_EXCITATION_MPS)
            if not ok:
                best = max(w.excitation for w in vel_windows)
                warnings.append(
                    f"axis {axis}: velocity barely excited (std at most {best:.2f} m/s"
                    f" < {MIN_VEL_EXCITATION_MPS} m/s); C_v and t_d are uncertain"
                )
            vel_windows, dropped = _consistent_velocity_windows(sig, vel_windows, data.dt_s, gravity_mps2, mass_kg)
            for w, r2 in dropped:
                warnings.append(
                    f"axis {axis}: velocity window {data.t_s[w.i0]:.1f}-{data.t_s[w.i1 - 1]:.1f} s left out"
                    f" (the model does not explain it alone: R^2 {r2:.2f})"
                )
            vel = fit_velocity(
                [sig.theta_drive_rad[w.i0 : w.i1] for w in vel_windows],
                [sig.v_mps[w.i0 : w.i1] for w in vel_windows],
                data.dt_s,
                gravity_mps2,
                mass_kg,
            )
            warnings += _bound_warn(axis, "2 C_v / m", vel.drag_per_s, DRAG_BOUNDS_PER_S, " 1/s")
            warnings += _bound_warn(axis, "t_d", vel.t_d_s, T_D_BOUNDS_S, " s")
            warnings += _rel_warn(axis, "C_v", vel.c_v, vel.c_v_ci95, " kg/s")
            warnings += _rel_warn(axis, "t_d", vel.t_d_s, vel.t_d_ci95_s, " s")
            if vel.quality.r2 < MIN_R2:
                warnings.append(f"axis {axis}: velocity model explains little (R^2 {vel.quality.r2:.2f})")
    return AxisResult(
        axis=axis,
        signals=sig,
        attitude_windows=tuple(windows),
        attitude=att,
        attitude_delayed=att_d,
        velocity_windows=tuple(vel_windows),
        velocity=vel,
        velocity_error=vel_err,
        warnings=tuple(warnings),
    )


def weighted_mean(values: list[float], ci95: list[float]) -> float:
    """Inverse-variance weighted mean ``sum(x_i / s_i^2) / sum(1 / s_i^2)`` (``s_i`` the 95 %
    half-widths); the plain mean when any interval is zero or not finite."""
    x = np.asarray(values, dtype=float)
    s = np.asarray(ci95, dtype=float)
    if x.size == 0:
        raise ValueError("no values to combine")
    if not np.all(np.isfinite(s) & (s > 0)):
        return float(np.mean(x))
    w = 1.0 / s**2
    return float(np.sum(w * x) / np.sum(w))


def combined_model(results: list[AxisResult], with_delay: bool = False) -> dict[str, float]:
    """One model for the gains file from the fitted axes.

    The paper designs one controller for both axes from one model, so with ``--axis both`` the
    per-axis fits are combined by their confidence (inverse-variance weighted mean): an axis the
    flight barely excited does not drag the model away from a well-determined one. The
    per-axis values go into the gains file's header comment.
    Keys: ``k_att, t_att_s`` and, when every axis has a velocity fit, ``c_v, t_d_s``.
    ``with_delay``: the attitude loop from the dead-time fit (``K e^(-tau s) / (T s + 1)``): its
    ``k_att, t_att_s`` and ``t_delay_s`` (beyond eq. 5: the design then models the dead time).
    """
    atts = [r.attitude_delayed if with_delay else r.attitude for r in results]
    out = {
        "k_att": weighted_mean([a.k_att for a in atts], [a.k_att_ci95 for a in atts]),
        "t_att_s": weighted_mean([a.t_att_s for a in atts], [a.t_att_ci95_s for a in atts]),
    }
    if with_delay:
        out["t_delay_s"] = weighted_mean([a.delay_s for a in atts], [a.delay_ci95_s for a in atts])
    vels = [r.velocity for r in results]
    if vels and all(v is not None for v in vels):
        out["c_v"] = weighted_mean([v.c_v for v in vels], [v.c_v_ci95 for v in vels])  # type: ignore[union-attr]
        out["t_d_s"] = weighted_mean([v.t_d_s for v in vels], [v.t_d_ci95_s for v in vels])  # type: ignore[union-attr]
    return out
