"""Pure signal preparation for identification: attitude angles, resampling, heading frame,
and the choice of the data segments to fit (numpy in, numpy out; no files).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def quat_to_euler_rad(q_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch, yaw (rad) of unit quaternions ``q = [w, x, y, z]`` (N x 4).

    PX4 convention: Hamilton quaternion rotating body FRD into NED, Euler Z-Y-X:
    ``roll = atan2(2(wx + yz), 1 - 2(x^2 + y^2))``, ``pitch = asin(2(wy - zx))``,
    ``yaw = atan2(2(wz + xy), 1 - 2(y^2 + z^2))``.
    """
    q = np.asarray(q_wxyz, dtype=float)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    # a zero quaternion (uninitialised setpoint) becomes NaN instead of a fake level attitude
    q = np.where(norm > 1e-6, q / np.where(norm > 1e-6, norm, 1.0), np.nan)
    w, x, y, z = q.T
    roll_rad = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch_rad = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw_rad = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll_rad, pitch_rad, yaw_rad


def clean_time_us(t_us: np.ndarray) -> np.ndarray:
    """Indices that make a timestamp series strictly increasing (sorted, duplicates dropped).

    Logs with a corrupt message can carry a zero or repeated timestamp; those samples go.
    """
    t = np.asarray(t_us, dtype=np.int64)
    order = np.argsort(t, kind="stable")
    t_sorted = t[order]
    keep = np.r_[True, np.diff(t_sorted) > 0] & (t_sorted > 0)
    return order[keep]


def uniform_grid_s(t0_s: float, t1_s: float, rate_hz: float) -> np.ndarray:
    """Sample times ``t0, t0 + 1/rate, ...`` up to ``t1`` (s)."""
    n = int(np.floor((t1_s - t0_s) * rate_hz + 1e-9)) + 1
    return t0_s + np.arange(max(n, 0)) / rate_hz


def resample_linear(t_src_s: np.ndarray, x_src: np.ndarray, t_grid_s: np.ndarray, max_gap_s: float) -> np.ndarray:
    """Linear interpolation onto ``t_grid_s``; NaN outside the data and inside gaps > ``max_gap_s``.

    A gap means the topic was not logged (dropout); interpolating across it would invent data.
    """
    t_src_s = np.asarray(t_src_s, dtype=float)
    x_src = np.asarray(x_src, dtype=float)
    out = np.full(t_grid_s.shape, np.nan)
    if t_src_s.size < 2:
        return out
    finite = np.isfinite(x_src)
    t_ok, x_ok = t_src_s[finite], x_src[finite]
    if t_ok.size < 2:
        return out
    out = np.interp(t_grid_s, t_ok, x_ok)
    # the source interval around each grid time must be short
    j = np.clip(np.searchsorted(t_ok, t_grid_s), 1, t_ok.size - 1)
    gap_s = t_ok[j] - t_ok[j - 1]
    bad = (t_grid_s < t_ok[0]) | (t_grid_s > t_ok[-1]) | (gap_s > max_gap_s)
    out[bad] = np.nan
    return out


def resample_hold(
    t_src_s: np.ndarray, x_src: np.ndarray, t_grid_s: np.ndarray, before: float = 0.0, tolerance_s: float = 1e-6
) -> np.ndarray:
    """Zero-order hold (last value at or before each grid time); ``before`` ahead of the first sample.

    For flags and states (armed, landed, valid), which hold until the next message. A sample
    up to ``tolerance_s`` after a grid time counts as at it: a record's ``100.2 - 100.0`` is
    ``0.2000000000000028``, and must not shift a flag by one tick.
    """
    t_src_s = np.asarray(t_src_s, dtype=float)
    x_src = np.asarray(x_src, dtype=float)
    if t_src_s.size == 0:
        return np.full(t_grid_s.shape, before)
    i = np.searchsorted(t_src_s, t_grid_s + tolerance_s, side="right") - 1
    return np.where(i >= 0, x_src[np.clip(i, 0, None)], before)


def heading_frame_velocity_mps(vn_mps: np.ndarray, ve_mps: np.ndarray, yaw_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward and right velocity (m/s): NED horizontal velocity rotated by ``-yaw``.

    ``v_fwd = vn cos(yaw) + ve sin(yaw)``, ``v_right = -vn sin(yaw) + ve cos(yaw)``.
    """
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return vn_mps * c + ve_mps * s, -vn_mps * s + ve_mps * c


def axis_attitude_rad(axis: str, roll_rad: np.ndarray, pitch_rad: np.ndarray) -> np.ndarray:
    """The paper's ``theta`` for one heading-frame axis: the angle whose positive sign
    accelerates the vehicle along the positive axis (eq. 5: ``v' ~ +g theta``).

    PX4 pitch is positive nose-up, and nose-up accelerates *backwards*, so the forward axis
    uses ``theta = -pitch`` (forward accel ``= -g pitch``); the right axis uses
    ``theta = +roll`` (right wing down accelerates to the right, accel ``= +g roll``).
    K_att and T_att are the same either way; only the velocity fit needs the sign.
    """
    if axis == "x":
        return -np.asarray(pitch_rad, dtype=float)
    if axis == "y":
        return np.asarray(roll_rad, dtype=float)
    raise ValueError(f"axis must be 'x' or 'y' (got {axis!r})")


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges ``[i0, i1)`` of the consecutive True stretches of ``mask``."""
    m = np.asarray(mask, dtype=bool).astype(np.int8)
    edges = np.diff(np.r_[0, m, 0])
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return list(zip(starts.tolist(), ends.tolist()))


@dataclass(frozen=True)
class Window:
    """A stretch ``[i0, i1)`` of the uniform grid to fit, and its excitation (std of the input)."""

    i0: int
    i1: int
    excitation: float

    @property
    def n(self) -> int:
        return self.i1 - self.i0


def split_windows(
    mask: np.ndarray,
    excitation_signal: np.ndarray,
    rate_hz: float,
    min_len_s: float = 3.0,
    max_len_s: float = 20.0,
    trim_s: float = 1.0,
) -> list[Window]:
    """Cut the True stretches of ``mask`` into fitting windows.

    Each stretch loses ``trim_s`` at both ends (take-off, touch-down and the edges of a validity
    gap are not the model's regime), is split into near-equal windows of at most ``max_len_s``
    (each window gets its own initial state, so a long output-error simulation cannot drift),
    and windows shorter than ``min_len_s`` are dropped. ``excitation`` is the standard deviation
    of ``excitation_signal`` over the window (its units).
    """
    trim = int(round(trim_s * rate_hz))
    min_n = max(int(round(min_len_s * rate_hz)), 2)
    max_n = max(int(round(max_len_s * rate_hz)), min_n)
    windows: list[Window] = []
    for i0, i1 in true_runs(mask):
        i0, i1 = i0 + trim, i1 - trim
        n = i1 - i0
        if n < min_n:
            continue
        pieces = int(np.ceil(n / max_n))
        bounds = np.linspace(i0, i1, pieces + 1).round().astype(int)
        for a, b in zip(bounds[:-1], bounds[1:]):
            if b - a >= min_n:
                windows.append(Window(int(a), int(b), float(np.nanstd(excitation_signal[a:b]))))
    return windows


@dataclass(frozen=True)
class FlightData:
    """One flight, time-aligned on a uniform grid at the controller rate.

    ``t_s`` counts from the first data sample of the log (not the log header's start time).
    Angles in rad (PX4 Euler Z-Y-X, FRD body in NED); NaN where the topic had no data.
    Velocities NED (m/s), NaN where the source flagged them invalid or had a gap.
    ``velocity_source`` names where the velocity came from (for error messages), e.g.
    ``"vehicle_local_position (v_xy_valid)"``; ``notes`` are reader warnings to show the user.
    """

    source: str
    rate_hz: float
    t_s: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    roll_sp_rad: np.ndarray
    pitch_sp_rad: np.ndarray
    vn_mps: np.ndarray
    ve_mps: np.ndarray
    airborne: np.ndarray
    velocity_source: str
    notes: tuple[str, ...] = ()
    # the vertical axis (``identify --axis z``), None when the log lacks them: climb rate NED down
    # (m/s), the collective sent (0..1) and the hover thrust it is relative to
    vd_mps: np.ndarray | None = None
    thrust_norm: np.ndarray | None = None
    hover_thrust: np.ndarray | None = None

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def attitude_ok(self) -> np.ndarray:
        """Samples with both the attitude and its setpoint."""
        return np.isfinite(self.roll_rad + self.pitch_rad + self.yaw_rad + self.roll_sp_rad + self.pitch_sp_rad)

    @property
    def velocity_ok(self) -> np.ndarray:
        """Samples with a valid horizontal velocity."""
        return np.isfinite(self.vn_mps + self.ve_mps)
